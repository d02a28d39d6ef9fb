"""Training throughput of the nlwfs_train engine: samples/s for the paper and quick networks,
per precision, on this machine's device, and the share of an epoch spent outside the pure
forward + backward + Adam step (reading the split, cnn+mvm targets, validation, checkpoint).

    python benchmarks/train_throughput.py --out benchmarks/results            # GPU: < 5 min
    python benchmarks/train_throughput.py --quick --out /tmp/tt               # CPU, CI size

For each network (paper: 2 x 64 x 64 -> 848 modes; quick: 2 x 32 x 32 -> 216) it builds a
synthetic dataset of that shape in memory (the preset's real configuration, random inputs and
coefficients, a random MVM, mode cnn+mvm, so that the targets ``c - R s`` are computed as in a
real run), then

1. times ``--steps`` pure training steps on batches already on the device (after a warm-up;
   CUDA synchronised): the floor an epoch cannot beat;
2. runs ``nlwfs_train.train`` for 2 epochs on the whole split (full size: 64,000 + 16,000
   samples for paper, 16,000 + 4,000 for quick; ``--quick``: 640 + 160 and 3,200 + 800) and
   takes the second epoch (the first includes the warm-up) and the one-off read of the split;

and reports ``epoch_s / pure`` (target <= 1.15), samples/s, and, from the
measured per-sample costs, the time of 100 paper-size epochs (64,000 + 16,000 samples) for one
and for six models. ``pure`` is, on the CPU, the time the epoch itself spent inside its steps
(synchronous there, so measured in the same seconds as the epoch: a shared machine's slow
periods hit both alike) and, on a GPU (asynchronous steps), ``batches x`` the pure step time of
1. The JSON goes to ``--out`` (``train_throughput_<date>_<device>.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch (see nlwfs_train.cli)

import nlwfs  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from nlwfs_train.data import ResidentData, TrainingData  # noqa: E402
from nlwfs_train.device import (  # noqa: E402
    Dist,  # noqa: E402
    resolve_device,
    resolve_precision,
)
from nlwfs_train.model import ReconstructorCNN  # noqa: E402
from nlwfs_train.mvm import load_mvm  # noqa: E402
from nlwfs_train.train import TrainConfig, _Stepper, train  # noqa: E402

FULL = {"paper": (64_000, 16_000), "quick": (16_000, 4_000)}
QUICK = {"paper": (640, 160), "quick": (3_200, 800)}


class SyntheticDataset:
    """The attributes of ``nlwfs.dataset.open`` over random in-memory arrays of a preset's
    shape (numpy arrays index like the store's lazy arrays)."""

    def __init__(self, preset: str, n_train: int, n_val: int, seed: int = 0) -> None:
        self.config = nlwfs.Config.preset(preset)
        sim = nlwfs.Simulator(self.config)
        n, m = self.config.output_pixels, sim.num_actuators
        total = n_train + n_val
        rng = np.random.default_rng(seed)
        self.measurements = rng.uniform(-0.3, 0.3, (total, 2, n, n)).astype(np.float32)
        self.coefficients = (rng.standard_normal((total, m)) * 0.3).astype(np.float32)
        perm = rng.permutation(total)
        self.train_indices = np.sort(perm[:n_train])
        self.val_indices = np.sort(perm[n_train:])
        self.metadata = {"config_hash": self.config.hash(), "seed": seed}
        r = (rng.standard_normal((m, sim.num_measurements)) * 1e-3).astype(np.float32)
        self.mvm = load_mvm(r, config_hash=self.config.hash())

    def __len__(self) -> int:
        return self.measurements.shape[0]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def pure_step_s(
    data: TrainingData, cfg: TrainConfig, device: torch.device, steps: int, warmup: int
) -> float:
    """Seconds per forward + backward + Adam step on device-resident batches (median of 3
    timed runs of ``steps`` steps)."""
    res = ResidentData(data, device, device)
    batches = []
    for b in res.train_batches(0, 0, cfg.batch_size):
        if b.size == cfg.batch_size:
            batches.append(b)
        if len(batches) >= min(steps, 64):
            break
    model = ReconstructorCNN(data.n, data.num_modes, seed=0).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, fused=device.type == "cuda")
    precision = resolve_precision(cfg.precision, device, warn=False)
    step = _Stepper(model, model, opt, cfg, device, precision, Dist())
    for k in range(warmup):
        step(batches[k % len(batches)])
    times = []
    for _ in range(3):
        _sync(device)
        t0 = time.perf_counter()
        for k in range(steps):
            step(batches[k % len(batches)])
        _sync(device)
        times.append((time.perf_counter() - t0) / steps)
    return sorted(times)[1]


def run_one(preset: str, precision: str, args: argparse.Namespace, device: torch.device) -> dict:
    n_train, n_val = (QUICK if args.quick else FULL)[preset]
    t0 = time.perf_counter()
    ds = SyntheticDataset(preset, n_train, n_val)
    data = TrainingData(ds, "cnn+mvm", ds.mvm)
    t_make = time.perf_counter() - t0
    cfg = TrainConfig(
        mode="cnn+mvm",
        epochs=2,
        device=str(device),
        precision=precision,
        progress=False,
        export=False,
        threads=args.threads,
        compile=args.compile,
    )
    step_s = pure_step_s(data, cfg, device, args.steps, args.warmup)
    logs: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = train(data, tmp, cfg, log=logs.append)
        wall = time.perf_counter() - t0
    h = res.history[-1]
    read = re.search(r"read in ([\d.]+) s", " ".join(logs))
    nb = data.num_train_batches(cfg.batch_size)
    floor = h["step_s"] if device.type == "cpu" else nb * step_s
    val_s = h["epoch_s"] - h["train_s"]
    per_train = h["train_s"] / n_train
    per_val = val_s / n_val
    full_train, full_val = FULL["paper"]
    # 100 paper-size epochs at this network's per-sample costs (meaningful for paper).
    hundred = 100 * (per_train * full_train + per_val * full_val)
    return {
        "network": preset,
        "input": [2, data.n, data.n],
        "modes": data.num_modes,
        "precision": h["precision"],
        "device": h["device"],
        "threads": torch.get_num_threads(),
        "compile": args.compile or "off",
        "train_samples": n_train,
        "val_samples": n_val,
        "batches": nb,
        "step_ms": round(1e3 * step_s, 3),
        "pure_samples_per_s": round(cfg.batch_size / step_s, 1),
        "epoch_s": round(h["epoch_s"], 3),
        "epoch_train_s": round(h["train_s"], 3),
        "epoch_val_s": round(val_s, 3),
        "epoch_steps_s": round(h["step_s"], 3),
        "pure_s": round(floor, 3),
        "pure_from": "steps inside the epoch" if device.type == "cpu" else "batches x step_ms",
        "epoch_over_pure": round(h["epoch_s"] / floor, 3),
        "outside_step_share": round(1 - floor / h["epoch_s"], 3),
        "samples_per_s": round(h["samples_per_s"], 1),
        "read_split_s": float(read.group(1)) if read else None,
        "synthetic_data_s": round(t_make, 2),
        "train_call_s": round(wall, 2),
        "projected_100_paper_epochs_min": round(hundred / 60, 2),
        "projected_6_models_min": round(6 * hundred / 60, 2),
    }


def machine(device: torch.device) -> dict:
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    info = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %z"),
        "host_cpu": cpu,
        "cpus": os.cpu_count(),
        "kernel_tier": nlwfs.cpu_features()["tier"],
        "platform": platform.platform(),
        "versions": {"nlwfs": nlwfs.__version__, "torch": torch.__version__},
        "device": str(device),
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
        info["gpus"] = torch.cuda.device_count()
    return info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", required=True, help="folder for the JSON")
    p.add_argument("--quick", action="store_true", help="small epochs (CPU, CI)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--networks", default="paper,quick", help="paper,quick")
    p.add_argument(
        "--precisions",
        default="auto",
        help="comma list of fp32,bf16,fp16 (default auto: fp32 and, where the hardware has "
        "bf16 units, bf16)",
    )
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--steps", type=int, default=20, help="timed pure steps per run (x3)")
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument(
        "--compile",
        nargs="?",
        const="default",
        default="",
        help="torch.compile mode (default, reduce-overhead = CUDA graphs, max-autotune)",
    )
    args = p.parse_args(argv)
    device = resolve_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.precisions == "auto":
        precisions = ["fp32"]
        if resolve_precision("auto", device, warn=False) == "bf16":
            precisions.append("bf16")
    else:
        precisions = [s.strip() for s in args.precisions.split(",") if s.strip()]
    nets = [s.strip() for s in args.networks.split(",") if s.strip()]
    for net in nets:
        if net not in FULL:
            raise SystemExit(f"unknown network {net!r}: choose from {sorted(FULL)}")
    info = machine(device)
    print(json.dumps(info), file=sys.stderr, flush=True)
    rows = []
    for net in nets:
        for prec in precisions:
            r = run_one(net, prec, args, device)
            rows.append(r)
            print(json.dumps(r), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = re.sub(r"[^A-Za-z0-9]+", "-", info.get("gpu", info["host_cpu"])).strip("-")[:40]
    path = out / f"train_throughput_{time.strftime('%Y-%m-%d')}_{device.type}_{tag}.json"
    path.write_text(json.dumps({"machine": info, "quick": args.quick, "runs": rows}, indent=1))
    print(
        f"\n{'network':8} {'prec':5} {'step ms':>8} {'samples/s':>10} {'epoch s':>8} "
        f"{'epoch/pure':>10} {'outside':>8} {'100 ep (paper)':>15}"
    )
    for r in rows:
        print(
            f"{r['network']:8} {r['precision']:5} {r['step_ms']:8.2f} {r['samples_per_s']:10.0f} "
            f"{r['epoch_s']:8.2f} {r['epoch_over_pure']:10.3f} "
            f"{100 * r['outside_step_share']:7.1f}%"
            + (
                f" {r['projected_100_paper_epochs_min']:12.1f} min"
                if r["network"] == "paper"
                else ""
            )
        )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
