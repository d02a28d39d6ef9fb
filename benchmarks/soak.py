#!/usr/bin/env python
"""Soak: a long closed loop with resident memory sampled (issue #27).

    python benchmarks/soak.py [--total 1000000] [--iterations 10000] [--out benchmarks/results]

At the quick preset (r0 = 20 cm, v = 10 m/s, where its loop locks at ~55 % Strehl), the MVM and a
CNN+MVM (``--model``; default: a network trained here for one epoch on 4,000 samples, so that it
is a real, if weak, correction) run ``--total`` iterations each, as calls of ``nlwfs.closed_loop``
with ``--iterations`` iterations x one run per core, on one reconstructor object. A third segment
repeats the MVM with the DM stroke limited to ``--stroke`` rad, so that clipping is exercised.
After every call the script records the process's resident memory (``/proc/self/statm``), the
mean Strehl of each run's last 100 iterations, the clipped-actuator count and any NaN.

Passes when no value is NaN or outside [0, 1], the resident memory after the first call grows by
less than ``--rss-mb`` MB over the rest of the segment, and the per-call Strehl of the second
half agrees with the first half (difference below 4 standard errors; the calls are independent
runs). Writes ``soak_<date>_<cpu>.json`` and ``.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import re
import tempfile
import time
from pathlib import Path

import nlwfs
import numpy as np
from nlwfs.cpu import cpu_summary


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def train_model(cfg: nlwfs.Config, mvm_path: Path, out: Path) -> Path:
    """A one-epoch CNN+MVM on 4,000 quick samples (nlwfs_train; ~30 s on 2 cores)."""
    from nlwfs import dataset
    from nlwfs_train.cli import main as train_main

    ds = out / "soak.zarr"
    dataset.generate(cfg, 4000, ds, seed=21, progress=False, highorder={"fraction": 0.25})
    rc = train_main(
        [
            "--data",
            str(ds),
            "--mode",
            "cnn+mvm",
            "--mvm",
            str(mvm_path),
            "--out",
            str(out),
            "--epochs",
            "1",
            "--eps",
            "0.1",
            "--no-onnx",
            "--no-progress",
        ]
    )
    if rc:
        raise SystemExit(f"training the soak model failed ({rc})")
    return out / "cnn_mvm.safetensors"


def segment(name: str, cfg: nlwfs.Config, rec: object, total: int, seed: int) -> dict:
    runs = max(1, nlwfs._native.num_threads())
    calls = max(2, math.ceil(total / (runs * cfg.iterations)))
    rows = []
    t0 = time.perf_counter()
    for k in range(calls):
        res = nlwfs.closed_loop(cfg, rec, runs=runs, seed=seed + k * runs, progress=False)
        s = res.strehl
        rows.append(
            {
                "call": k,
                "iterations": int(s.size),
                "rss_mb": rss_mb(),
                "strehl_last100": [float(x) for x in s[:, -100:].mean(axis=1)],
                "nan": int(np.isnan(s).sum() + np.isnan(res.residual_rms).sum()),
                "out_of_range": int(((s < 0) | (s > 1)).sum()),
                "clipped": int(res.clipped.sum()),
            }
        )
        print(
            f"  {name} call {k + 1}/{calls}: RSS {rows[-1]['rss_mb']:.1f} MB, Strehl "
            f"{100 * np.mean(rows[-1]['strehl_last100']):.1f} %, clipped {rows[-1]['clipped']}",
            flush=True,
        )
    dt = time.perf_counter() - t0
    return {"name": name, "runs_per_call": runs, "calls": rows, "seconds": dt}


def judge(seg: dict, rss_limit_mb: float) -> dict:
    calls = seg["calls"]
    rss = [c["rss_mb"] for c in calls]
    growth = max(rss[1:]) - rss[0] if len(rss) > 1 else 0.0
    per_run = [x for c in calls for x in c["strehl_last100"]]
    half = len(calls) // 2
    a = np.array([x for c in calls[:half] for x in c["strehl_last100"]])
    b = np.array([x for c in calls[half:] for x in c["strehl_last100"]])
    se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size) if a.size > 1 else 0.0
    drift = float(b.mean() - a.mean())
    checks = {
        "no_nan": all(c["nan"] == 0 for c in calls),
        "strehl_in_0_1": all(c["out_of_range"] == 0 for c in calls),
        "rss_flat": growth < rss_limit_mb,
        "strehl_stable": abs(drift) <= 4 * se or abs(drift) < 1e-4,
    }
    return {
        "iterations": sum(c["iterations"] for c in calls),
        "rss_first_mb": rss[0],
        "rss_growth_after_first_mb": growth,
        "strehl_mean_pct": 100 * float(np.mean(per_run)),
        "strehl_drift_pct": 100 * drift,
        "strehl_drift_se_pct": 100 * se,
        "clipped_total": sum(c["clipped"] for c in calls),
        "checks": checks,
        "pass": all(checks.values()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--total", type=int, default=1_000_000, help="iterations per segment")
    p.add_argument("--iterations", type=int, default=10_000, help="iterations per run")
    p.add_argument("--model", help="a CNN+MVM export for the quick preset (default: train one)")
    p.add_argument("--mvm", help="its MVM (with --model)")
    p.add_argument("--stroke", type=float, default=0.5, help="stroke limit of segment 3 (rad)")
    p.add_argument("--rss-mb", type=float, default=5.0, help="allowed RSS growth (MB)")
    p.add_argument("--out", default="benchmarks/results")
    a = p.parse_args()

    cfg = nlwfs.Config.preset("quick", r0_m=0.20, wind_ms=10.0, iterations=a.iterations)
    print(f"soak: {cpu_summary()}; {a.total} iterations per segment", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmpd = Path(tmp)
        if a.model:
            if not a.mvm:
                raise SystemExit("--model needs --mvm")
            mvm_path, model = Path(a.mvm), Path(a.model)
        else:
            mvm = nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=1)
            mvm_path = tmpd / "mvm.safetensors"
            mvm.save(mvm_path)
            model = train_model(cfg, mvm_path, tmpd)
        mvm = nlwfs.Mvm.load(mvm_path, precision="int16-factored")
        rec = nlwfs.Reconstructor.load(model, mvm=nlwfs.Mvm.load(mvm_path), precision="int8")
        segs = [
            segment("MVM", cfg, mvm, a.total, 0),
            segment("CNN+MVM (int8)", cfg, rec, a.total, 0),
            segment(
                f"MVM, stroke {a.stroke:g} rad",
                cfg.replace(stroke_limit_rad=a.stroke),
                mvm,
                a.total,
                0,
            ),
        ]
    for s in segs:
        s["verdict"] = judge(s, a.rss_mb)
        v = s["verdict"]
        print(
            f"{s['name']}: {v['iterations']} iterations in {s['seconds']:.0f} s; RSS "
            f"{v['rss_first_mb']:.1f} MB, growth after the first call "
            f"{v['rss_growth_after_first_mb']:+.2f} MB; Strehl {v['strehl_mean_pct']:.2f} %, "
            f"drift {v['strehl_drift_pct']:+.2f} +- {v['strehl_drift_se_pct']:.2f}; clipped "
            f"{v['clipped_total']}; {'PASS' if v['pass'] else 'FAIL'} {v['checks']}",
            flush=True,
        )
    stamp = _dt.date.today().isoformat()
    cpu = re.sub(r"[^A-Za-z0-9]+", "-", cpu_summary().split(";")[0]).strip("-")[:40]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    base = out / f"soak_{stamp}_{cpu}"
    result = {
        "nlwfs": nlwfs.__version__,
        "cpu": cpu_summary(),
        "machine": platform.platform(),
        "config": cfg.to_dict(),
        "total": a.total,
        "segments": segs,
        "pass": all(s["verdict"]["pass"] for s in segs),
    }
    base.with_suffix(".json").write_text(json.dumps(result, indent=1))
    _plot(segs, base.with_suffix(".png"))
    print(f"wrote {base}.json / .png; {'PASS' if result['pass'] else 'FAIL'}")
    raise SystemExit(0 if result["pass"] else 1)


def _plot(segs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for s in segs:
        it = np.cumsum([c["iterations"] for c in s["calls"]])
        ax1.plot(it, [c["rss_mb"] for c in s["calls"]], "o-", ms=3, label=s["name"])
        ax2.plot(
            it,
            [100 * np.mean(c["strehl_last100"]) for c in s["calls"]],
            "o-",
            ms=3,
            label=s["name"],
        )
    ax1.set(xlabel="iterations (all runs)", ylabel="resident memory (MB)", title="RSS")
    ax2.set(xlabel="iterations (all runs)", ylabel="Strehl, last 100 (%)", title="Strehl per call")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
