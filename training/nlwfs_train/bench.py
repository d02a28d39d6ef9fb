"""Seconds per training epoch on this machine, with synthetic data of a preset's shape.

    python -m nlwfs_train.bench --preset quick --threads 2            # fp32 and bf16
    python -m nlwfs_train.bench --preset paper --threads 2 --batches 200

Times ``--batches`` training steps (Adam, batch 64, the real ``train_step``; after
``--warmup`` steps) and one validation pass over ``--val-batches`` batches of 256, then
extrapolates to an epoch of ``--train`` samples plus ``--val`` validation samples (defaults: the
80/20 split of 20,000 samples for quick, of 80,000 for paper). With ``--batches 0`` it runs a
whole epoch.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: see cli._passive_openmp

import numpy as np  # noqa: E402
import torch  # noqa: E402

from .data import Batch  # noqa: E402
from .model import ReconstructorCNN, count_parameters  # noqa: E402
from .train import TrainConfig, train_step  # noqa: E402

SIZES = {"quick": (32, 216, 16000, 4000), "paper": (64, 848, 64000, 16000)}


def bench(
    n: int,
    modes: int,
    n_train: int,
    n_val: int,
    bf16: bool,
    batches: int,
    warmup: int,
    val_batches: int,
    seed: int = 0,
) -> dict:
    rng = np.random.default_rng(seed)
    bs = 64
    steps = batches if batches > 0 else -(-n_train // bs)
    pool = 64 * 32  # a pool of distinct samples, cycled
    x = rng.uniform(-0.3, 0.3, (pool, 2, n, n)).astype(np.float32)
    c = (rng.standard_normal((pool, modes)) * 0.3).astype(np.float32)
    cp = np.mean(c**2, axis=1).astype(np.float32)
    model = ReconstructorCNN(n, modes, seed=seed)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    cfg = TrainConfig(precision="bf16" if bf16 else "fp32", device="cpu")

    def batch(k: int, size: int) -> Batch:
        i = (k * size) % (pool - size + 1)
        return Batch(x[i : i + size], c[i : i + size], cp[i : i + size])

    model.train()
    for k in range(warmup):
        train_step(model, opt, batch(k, bs), cfg)
    t0 = time.perf_counter()
    for k in range(steps):
        train_step(model, opt, batch(k, bs), cfg)
    t_step = (time.perf_counter() - t0) / steps
    model.eval()
    with torch.inference_mode():
        model(torch.from_numpy(batch(0, 256).x))
        t0 = time.perf_counter()
        for k in range(val_batches):
            model(torch.from_numpy(batch(k, 256).x))
        t_val = (time.perf_counter() - t0) / max(1, val_batches)
    train_s = t_step * (-(-n_train // bs))
    val_s = t_val * (-(-n_val // 256))
    return {
        "input": [2, n, n],
        "modes": modes,
        "parameters": count_parameters(model),
        "threads": torch.get_num_threads(),
        "precision": "bf16 autocast" if bf16 else "fp32",
        "timed_steps": steps,
        "ms_per_step": round(1e3 * t_step, 2),
        "ms_per_val_batch_256": round(1e3 * t_val, 2),
        "train_samples": n_train,
        "val_samples": n_val,
        "epoch_s": round(train_s + val_s, 1),
        "train_s": round(train_s, 1),
        "val_s": round(val_s, 1),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nlwfs_train.bench", description=__doc__)
    p.add_argument("--preset", choices=sorted(SIZES), default="quick")
    p.add_argument("--train", type=int, help="training samples per epoch")
    p.add_argument("--val", type=int, help="validation samples per epoch")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batches", type=int, default=0, help="timed steps (0: a full epoch)")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--val-batches", type=int, default=8)
    p.add_argument("--precision", choices=("fp32", "bf16", "both"), default="both")
    p.add_argument("--epochs", type=int, default=20, help="for the total-time estimate")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    n, modes, n_train, n_val = SIZES[args.preset]
    n_train = args.train or n_train
    n_val = args.val or n_val
    precisions = {"fp32": [False], "bf16": [True], "both": [False, True]}[args.precision]
    for bf16 in precisions:
        r = bench(n, modes, n_train, n_val, bf16, args.batches, args.warmup, args.val_batches)
        r["estimate_min"] = round(r["epoch_s"] * args.epochs / 60, 1)
        r["estimate_epochs"] = args.epochs
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
