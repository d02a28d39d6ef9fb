#!/usr/bin/env python
"""Closed-loop Strehl of the MVM's reduced precisions against fp32, paired run by run.

    python benchmarks/loop_precision.py [--runs 12] [--iterations 600] [--r0 10 20] [--wind 10]

Calibrates the MVM once (paper preset, the paper's alpha rule), saves it and reloads it at each
precision ("fp32", "int16", "int16-factored", "int8"). Every precision runs the same seeds, so
run k sees the same turbulence and photon noise draws; for each run the mean Strehl over the
last half of the iterations is compared with the fp32 run of the same seed. Prints, per r0 and
precision, the mean +- standard error of the paired differences (percentage points) and the
wall time per loop iteration (all runs in parallel on every core).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import nlwfs
import numpy as np
from nlwfs.cpu import cpu_summary

PRECISIONS = ("fp32", "int16", "int16-factored", "int8")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="paper")
    p.add_argument("--runs", type=int, default=12)
    p.add_argument("--iterations", type=int, default=600)
    p.add_argument("--r0", type=float, nargs="+", default=[10, 20], help="cm at 550 nm")
    p.add_argument("--wind", type=float, default=10.0, help="m/s")
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--json")
    a = p.parse_args()
    base = nlwfs.Config.preset(a.preset, iterations=a.iterations, wind_ms=a.wind)
    sim = nlwfs.Simulator(base)
    mvm = nlwfs.Mvm.calibrate(sim, seed=0)
    print(
        f"nlwfs {nlwfs.__version__}, python {platform.python_version()}, "
        f"{os.cpu_count()} cpus, {platform.platform()}; {cpu_summary()}"
    )
    print(
        f"{sim}\nMVM alpha = {mvm.alpha:.4g} (paper rule); {a.runs} paired runs per cell, "
        f"{a.iterations} iterations, Strehl averaged over the last {a.iterations // 2}, "
        f"v = {a.wind:g} m/s, seed {a.seed}"
    )
    results = []
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "mvm.safetensors")
        mvm.save(path)
        for r0 in a.r0:
            cfg = base.replace(r0_m=r0 / 100)
            per = {}
            for prec in PRECISIONS:
                m = nlwfs.Mvm.load(path, precision=prec)
                t = time.perf_counter()
                res = nlwfs.closed_loop(cfg, m, runs=a.runs, seed=a.seed, progress=False)
                dt = time.perf_counter() - t
                s = 100 * res.strehl[:, a.iterations // 2 :].mean(axis=1)
                per[prec] = (s, 1e3 * dt / a.iterations)
            print(
                f"\nr0 = {r0:g} cm: fp32 Strehl {per['fp32'][0].mean():.2f} % "
                f"(std over runs {per['fp32'][0].std(ddof=1):.2f})"
            )
            print(f"{'precision':>16} {'S - S_fp32 (pp)':>18} {'std err':>8} {'ms/iter':>8}")
            for prec in PRECISIONS:
                d_ = per[prec][0] - per["fp32"][0]
                se = d_.std(ddof=1) / np.sqrt(len(d_))
                print(f"{prec:>16} {d_.mean():>+18.3f} {se:>8.3f} {per[prec][1]:>8.3f}")
                results.append(
                    {
                        "r0_cm": r0,
                        "precision": prec,
                        "strehl_pct": per[prec][0].tolist(),
                        "diff_pp_mean": float(d_.mean()),
                        "diff_pp_stderr": float(se),
                        "wall_ms_per_iteration_all_runs": per[prec][1],
                    }
                )
    print(
        "(ms/iter: wall time of the whole call, all runs in parallel, divided by the "
        f"iterations of one run; nlwfs kernel tier {nlwfs.cpu_features()['tier']})"
    )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(
                {
                    "version": nlwfs.__version__,
                    "cpu_features": nlwfs.cpu_features(),
                    "alpha": mvm.alpha,
                    "args": vars(a),
                    "results": results,
                },
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
