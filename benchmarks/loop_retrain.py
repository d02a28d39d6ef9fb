#!/usr/bin/env python
"""Retraining on closed-loop data (issue #21): does a CNN+MVM improve when retrained on the
frames of its own loop?

    python benchmarks/loop_retrain.py --preset quick [--out benchmarks/results]
    python benchmarks/loop_retrain.py --preset paper --set beta=1 --mvm RUN/mvm/b1.safetensors \\
        --model RUN/models/b1_cnn_mvm.safetensors --ckpt RUN/models/b1_cnn_mvm.ckpt.pt

1. The base CNN+MVM: ``--model`` with its checkpoint ``--ckpt`` and MVM ``--mvm``, or, without
   them, one trained here (``--base-samples`` DM-shape samples, a quarter with fitting error, as
   the shipped models; ``--base-epochs``; the MVM by the paper's alpha rule).
2. Record: the base model's closed loop at every ``--condition`` (default Table 2's nine),
   ``--record-runs`` runs each (seeds 1000 + ...), steps ``--skip``, ``--skip + --every``, ...:
   each frame with the regularised least-squares DM fit of its residual as the target
   (``nlwfs.record_closed_loop``), into one store labelled with the MVM's config.
3. Retrain: ``nlwfs_train --init <base checkpoint>`` on that store, ``--epochs`` at ``--lr``.
4. Evaluate on other seeds (0 ...): MVM, base CNN+MVM and retrained CNN+MVM, ``--eval-runs``
   runs x the config's iterations per condition, the mean Strehl of the last 100 iterations per
   run, paired differences with standard errors (the paper's statistic).

Writes ``loop_retrain_<preset>_<date>_<cpu>.json`` and ``.md`` under ``--out``, stamped with the
nlwfs version and the machine.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import nlwfs
import numpy as np
from nlwfs import dataset
from nlwfs.cpu import cpu_summary

TABLE2 = [(r0, v) for r0 in (20.0, 10.0, 6.7) for v in (0.0, 5.0, 10.0)]


def _train(args: list[str]) -> None:
    cmd = [sys.executable, "-m", "nlwfs_train", *args, "--no-progress", "--no-onnx"]
    print("  $", " ".join(cmd[1:]), flush=True)
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(
            f"nlwfs_train failed ({r.returncode}):\n{r.stdout[-2000:]}{r.stderr[-2000:]}"
        )
    done = [line for line in r.stdout.splitlines() if line.startswith(("done:", "epoch"))]
    for line in done:
        print("   ", line, flush=True)


def _per_run(res: nlwfs.LoopResult) -> np.ndarray:
    return res.strehl[:, -min(100, res.strehl.shape[1]) :].mean(axis=1) * 100.0


def _paired(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = a - b
    return float(d.mean()), float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else 0.0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--preset", default="quick", choices=sorted(nlwfs.PRESETS))
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--mvm")
    p.add_argument("--model")
    p.add_argument("--ckpt")
    p.add_argument("--base-samples", type=int, default=16000)
    p.add_argument("--base-epochs", type=int, default=4)
    p.add_argument("--condition", action="append", metavar="R0_CM:WIND_MS")
    p.add_argument("--record-runs", type=int, default=8)
    p.add_argument("--every", type=int, default=5)
    p.add_argument("--skip", type=int, default=100)
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--eps", type=float, default=0.1)
    p.add_argument("--eval-runs", type=int, default=10)
    p.add_argument("--threads", type=int, default=None, help="torch threads for training")
    p.add_argument("--work", default="runs/loop_retrain", help="working folder")
    p.add_argument("--out", default="benchmarks/results")
    p.add_argument("--tag", default="", help="appended to the result files' names")
    a = p.parse_args()

    sets = {}
    for s in a.set:
        k, _, v = s.partition("=")
        sets[k] = json.loads(v)
    cfg = nlwfs.Config.preset(a.preset, **sets)
    conds = TABLE2
    if a.condition:
        conds = [tuple(float(x) for x in c.split(":")) for c in a.condition]
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    thr = [] if a.threads is None else ["--threads", str(a.threads)]
    t_all = time.perf_counter()
    print(f"nlwfs {nlwfs.__version__}; {cpu_summary()}; preset {a.preset} {sets}", flush=True)

    # 1. The base model.
    if a.model:
        if not (a.mvm and a.ckpt):
            raise SystemExit("--model needs its --mvm and --ckpt")
        mvm_path, model, ckpt = Path(a.mvm), Path(a.model), Path(a.ckpt)
    else:
        mvm_path = work / "mvm.safetensors"
        if not mvm_path.exists():
            nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=1).save(mvm_path)
        data = work / "base.zarr"
        if not data.exists():
            dataset.generate(
                cfg,
                a.base_samples,
                data,
                seed=0,
                highorder={"fraction": 0.25, "r0_range_m": [0.1, 0.4]},
                progress=False,
            )
        model, ckpt = work / "base.safetensors", work / "base.ckpt.pt"
        if not model.exists():
            print("base model:", flush=True)
            _train(
                ["--data", str(data), "--mode", "cnn+mvm", "--mvm", str(mvm_path)]
                + ["--out", str(work), "--name", "base", "--epochs", str(a.base_epochs)]
                + ["--lr-step", str(max(1, a.base_epochs // 2)), "--eps", str(a.eps), *thr]
            )
    mvm = nlwfs.Mvm.load(mvm_path)
    base = nlwfs.Reconstructor.load(model, mvm=mvm)
    t_base = time.perf_counter() - t_all

    # 2. Record the base model's loop.
    t0 = time.perf_counter()
    loop_cfgs = [cfg.replace(r0_m=r0 / 100.0, wind_ms=v) for r0, v in conds]
    recs = [
        nlwfs.record_closed_loop(
            c, base, runs=a.record_runs, seed=1000 + i, every=a.every, skip=a.skip, progress=False
        )
        for i, c in enumerate(loop_cfgs)
    ]
    store = work / "loop.zarr"
    dataset.write_recording(recs, store, config=mvm.config, overwrite=True, progress=False)
    n_frames = sum(len(r) for r in recs)
    t_record = time.perf_counter() - t0
    print(f"recorded {n_frames} frames in {t_record:.0f} s -> {store}", flush=True)

    # 3. Retrain from the base checkpoint.
    t0 = time.perf_counter()
    print("retrained model:", flush=True)
    _train(
        ["--data", str(store), "--mode", "cnn+mvm", "--mvm", str(mvm_path), "--out", str(work)]
        + ["--name", "retrained", "--epochs", str(a.epochs), "--lr", str(a.lr)]
        + ["--lr-step", str(max(1, a.epochs)), "--eps", str(a.eps), "--init", str(ckpt)]
        + ["--overwrite", *thr]
    )
    retrained = nlwfs.Reconstructor.load(work / "retrained.safetensors", mvm=mvm)
    t_train = time.perf_counter() - t0

    # 4. Evaluate on seeds the recording did not use.
    t0 = time.perf_counter()
    loop_mvm = nlwfs.Mvm.load(mvm_path, precision="int16-factored")
    rows = []
    for (r0, v), c in zip(conds, loop_cfgs, strict=True):
        s = {
            k: _per_run(nlwfs.closed_loop(c, rec, runs=a.eval_runs, seed=0, progress=False))
            for k, rec in (("mvm", loop_mvm), ("base", base), ("retrained", retrained))
        }
        d_base, se_base = _paired(s["retrained"], s["base"])
        d_mvm, se_mvm = _paired(s["retrained"], s["mvm"])
        rows.append(
            {
                "r0_cm": r0,
                "wind_ms": v,
                **{f"{k}_pct": float(x.mean()) for k, x in s.items()},
                **{f"{k}_std_pct": float(x.std(ddof=1)) for k, x in s.items()},
                "retrained_minus_base": d_base,
                "retrained_minus_base_se": se_base,
                "retrained_minus_mvm": d_mvm,
                "retrained_minus_mvm_se": se_mvm,
            }
        )
        print(
            f"  r0 {r0:g} cm, v {v:g} m/s: MVM {s['mvm'].mean():.1f}, base {s['base'].mean():.1f}, "
            f"retrained {s['retrained'].mean():.1f} % ({d_base:+.2f} +- {se_base:.2f} vs base)",
            flush=True,
        )
    t_eval = time.perf_counter() - t0

    cpu = re.sub(r"[^A-Za-z0-9]+", "-", nlwfs.cpu_features()["cpu"]).strip("-").lower()
    stamp = _dt.date.today().isoformat()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"loop_retrain_{a.preset}{'_' + a.tag if a.tag else ''}_{stamp}_{cpu}"
    doc = {
        "nlwfs_version": nlwfs.__version__,
        "machine": f"{cpu_summary()}; {platform.node()}",
        "date": stamp,
        "preset": a.preset,
        "config_overrides": sets,
        "mvm_alpha": mvm.alpha,
        "base_model": str(model),
        "settings": {
            k: getattr(a, k)
            for k in ("record_runs", "every", "skip", "epochs", "lr", "eps", "eval_runs")
        },
        "recorded_frames": n_frames,
        "seconds": {"base": t_base, "record": t_record, "train": t_train, "evaluate": t_eval},
        "rows": rows,
    }
    stem.with_suffix(".json").write_text(json.dumps(doc, indent=2))
    lines = [
        f"# Retraining on closed-loop data ({a.preset}{' ' + str(sets) if sets else ''})",
        "",
        f"nlwfs {nlwfs.__version__}, {cpu_summary()}, {stamp}. MVM alpha {mvm.alpha:.4g} (the "
        f"paper's rule), int16-factored in the loop. Recorded: {n_frames} frames from "
        f"{a.record_runs} runs per condition (seeds 1000+), every {a.every} steps after "
        f"{a.skip}; retrained {a.epochs} epochs at lr {a.lr:g} from the base checkpoint; "
        f"evaluated on {a.eval_runs} other runs per condition (seeds 0+), mean Strehl of the last "
        "100 iterations, paired differences +- standard error.",
        "",
        "| r0 (cm) | v (m/s) | MVM (%) | base CNN+MVM (%) | retrained (%) | retrained - base | "
        "retrained - MVM |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['r0_cm']:g} | {r['wind_ms']:g} | {r['mvm_pct']:.1f} | {r['base_pct']:.1f} | "
            f"{r['retrained_pct']:.1f} | {r['retrained_minus_base']:+.2f} +- "
            f"{r['retrained_minus_base_se']:.2f} | {r['retrained_minus_mvm']:+.2f} +- "
            f"{r['retrained_minus_mvm_se']:.2f} |"
        )
    lines += [
        "",
        f"Time: base {t_base:.0f} s, recording {t_record:.0f} s, retraining {t_train:.0f} s, "
        f"evaluation {t_eval:.0f} s.",
    ]
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {stem}.json and .md")


if __name__ == "__main__":
    main()
