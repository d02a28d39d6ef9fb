"""Is the trained network the same whatever ran it? Validation J of one model trained on the
same data in fp32 with several seeds (the seed noise), in bf16, with 2 processes
(DistributedDataParallel under torchrun) and, where there is one, on a CUDA GPU.

    python benchmarks/train_equivalence.py --data runs/quick/data/b1-3.zarr \\
        --mvm runs/quick/mvm/b1-3.safetensors --epochs 2 --out benchmarks/results

Each variant is a ``python -m nlwfs_train`` run (the quick preset's recipe: cnn+mvm, batch 64,
eps 0.1, lr 1e-3 halved every 4 epochs) for ``--epochs`` epochs; the table gives each one's
validation J per epoch and its distance from fp32 seed 0 in units of the seed-to-seed standard
deviation of the fp32 runs. Variants (``--variants``, comma separated): ``fp32:S`` (seed S),
``bf16:S``, ``ddp2:S`` (2 processes, fp32), ``cuda:S`` and ``cuda-bf16:S``; default
``fp32:0,fp32:1,fp32:2,ddp2:0,bf16:0`` plus ``cuda:0,cuda-bf16:0`` where torch sees a GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def has_cuda() -> bool:
    r = subprocess.run(
        [sys.executable, "-c", "import torch; print(int(torch.cuda.is_available()))"],
        capture_output=True,
        text=True,
    )
    return r.stdout.strip() == "1"


def run_variant(v: str, args: argparse.Namespace, work: Path) -> dict:
    kind, seed = v.split(":")
    out = work / v.replace(":", "_")
    cmd = [
        "--data", args.data, "--mode", "cnn+mvm", "--mvm", args.mvm, "--epochs", str(args.epochs),
        "--lr-step", "4", "--batch-size", "64", "--eps", "0.1", "--seed", seed, "--out", str(out),
        "--no-onnx", "--no-progress",
    ]  # fmt: skip
    threads = str(args.threads)
    if kind == "fp32":
        cmd += ["--device", "cpu", "--precision", "fp32", "--threads", threads]
    elif kind == "bf16":
        cmd += ["--device", "cpu", "--precision", "bf16", "--threads", threads]
    elif kind == "ddp2":
        per = str(max(1, args.threads // 2))
        cmd += ["--device", "cpu", "--precision", "fp32", "--threads", per]
    elif kind == "cuda":
        cmd += ["--device", "cuda", "--precision", "fp32"]
    elif kind == "cuda-bf16":
        cmd += ["--device", "cuda", "--precision", "bf16"]
    else:
        raise SystemExit(f"unknown variant {v!r}")
    if kind == "ddp2":
        launch = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
        full = [*launch, "--nproc_per_node", "2", "-m", "nlwfs_train", *cmd]
    else:
        full = [sys.executable, "-m", "nlwfs_train", *cmd]
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_WAIT_POLICY="PASSIVE")
    t0 = time.perf_counter()
    r = subprocess.run(full, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{v} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    hist = json.loads((out / "cnn_mvm.history.json").read_text())
    h = hist["history"]
    return {
        "variant": v,
        "seed": int(seed),
        "device": h[-1]["device"],
        "precision": h[-1]["precision"],
        "processes": h[-1].get("processes", 1),
        "val_J": [e["val_loss"] for e in h],
        "train_J": [e["train_loss"] for e in h],
        "final_val_J": h[-1]["val_loss"],
        "mvm_alone_J": hist["baseline"]["zero_val_loss"],
        "samples_per_s": h[-1].get("samples_per_s"),
        "wall_s": round(wall, 1),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--mvm", required=True)
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--variants")
    p.add_argument("--out", required=True, help="folder for the JSON")
    args = p.parse_args(argv)
    variants = args.variants or "fp32:0,fp32:1,fp32:2,ddp2:0,bf16:0" + (
        ",cuda:0,cuda-bf16:0" if has_cuda() else ""
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for v in [s.strip() for s in variants.split(",") if s.strip()]:
            r = run_variant(v, args, Path(tmp))
            rows.append(r)
            print(json.dumps(r), flush=True)
    fp32 = [r["final_val_J"] for r in rows if r["variant"].startswith("fp32:")]
    ref = next((r["final_val_J"] for r in rows if r["variant"] == "fp32:0"), None)
    sd = statistics.stdev(fp32) if len(fp32) >= 2 else None
    for r in rows:
        r["dev_from_fp32_seed0_in_seed_sd"] = (
            None if ref is None or not sd else round((r["final_val_J"] - ref) / sd, 3)
        )
    doc = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %z"),
        "data": args.data,
        "epochs": args.epochs,
        "seed_sd": sd,
        "runs": rows,
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"train_equivalence_{time.strftime('%Y-%m-%d')}.json"
    path.write_text(json.dumps(doc, indent=1))
    print(
        f"\n{'variant':12} {'device':7} {'prec':5} {'proc':>4} {'val J per epoch':30} "
        f"{'(J-J0)/sd':>9} {'wall s':>7}"
    )
    for r in rows:
        js = " ".join(f"{x:.5f}" for x in r["val_J"])
        d = r["dev_from_fp32_seed0_in_seed_sd"]
        print(
            f"{r['variant']:12} {r['device']:7} {r['precision']:5} {r['processes']:4d} {js:30} "
            f"{'' if d is None else f'{d:9.2f}'} {r['wall_s']:7.0f}"
        )
    print(f"seed sd of the fp32 final val J: {sd}; MVM alone: {rows[0]['mvm_alone_J']:.5f}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
