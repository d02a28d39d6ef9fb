#!/usr/bin/env python
"""MVM closed-loop Strehl next to the paper's Table 2 MVM column (beta = 1/3 by default).

    python benchmarks/closed_loop_mvm.py [--preset paper] [--runs 20] [--iterations 1000]

Calibrates the MVM (alpha by the paper's rule: validation RMS < 0.3 rad, 1e6 photons), runs
each (r0, v) condition, prints mean +- std over runs of the mean Strehl over the last 100
iterations, the alpha used, and the time per loop iteration.
"""

from __future__ import annotations

import argparse
import json
import time

import nlwfs
from nlwfs.cpu import cpu_summary

PAPER_MVM = {  # Table 2, MVM columns (%), beta -> {(r0 cm, v): (mean, std)}
    1 / 3: {
        (20, 0): (86.2, 0.5), (20, 5): (83.8, 0.6), (20, 10): (79.6, 0.9),
        (10, 0): (60.4, 1.3), (10, 5): (52.0, 1.8), (10, 10): (35.0, 3.4),
        (6.7, 0): (33.2, 2.7), (6.7, 5): (12.1, 4.7), (6.7, 10): (2.1, 0.5),
    },
    1.0: {
        (20, 0): (88.3, 0.5), (20, 5): (83.9, 0.9), (20, 10): (79.1, 1.2),
        (10, 0): (62.8, 2.0), (10, 5): (33.9, 8.4), (10, 10): (5.3, 2.6),
        (6.7, 0): (15.1, 9.0), (6.7, 5): (2.2, 0.6), (6.7, 10): (0.8, 0.1),
    },
}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--preset", default="paper")
    p.add_argument("--beta", type=float, default=1 / 3)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--iterations", type=int, default=1000)
    p.add_argument("--r0", type=float, nargs="+", default=[20, 10])
    p.add_argument("--wind", type=float, nargs="+", default=[0, 5, 10])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json")
    a = p.parse_args()
    base = nlwfs.Config.preset(a.preset, beta=a.beta, iterations=a.iterations)
    sim = nlwfs.Simulator(base)
    t0 = time.perf_counter()
    mvm = nlwfs.Mvm.calibrate(sim, seed=a.seed)
    t_cal = time.perf_counter() - t0
    cpu = nlwfs.cpu_features()
    print(
        f"{sim}\n{cpu_summary()}\n"
        f"MVM calibrated in {t_cal:.1f} s: alpha = {mvm.alpha:.4g} (paper rule)"
    )
    paper = {k: v for k, v in PAPER_MVM.items() if abs(k - a.beta) < 1e-9}
    paper = next(iter(paper.values()), {})
    rows = []
    head = ("r0 (cm)", "v (m/s)", "nlwfs MVM (%)", "paper MVM (%)", "ms/iter")
    print("\n{:>8} {:>8} {:>16} {:>15} {:>8}".format(*head))
    for r0 in a.r0:
        for v in a.wind:
            cfg = base.replace(r0_m=r0 / 100, wind_ms=v)
            t = time.perf_counter()
            res = nlwfs.closed_loop(cfg, mvm, runs=a.runs, seed=a.seed)
            dt = time.perf_counter() - t
            s = res.summary()
            ref = paper.get((r0, v)) or paper.get((round(r0, 1), v))
            ref_s = f"{ref[0]:.1f} +- {ref[1]:.1f}" if ref else "-"
            ms = 1e3 * dt * nlwfs._native.num_threads() / (a.runs * a.iterations)
            print(
                f"{r0:8.1f} {v:8.0f} {s['strehl_mean_pct']:8.1f} +- {s['strehl_std_pct']:4.1f}"
                f" {ref_s:>15} {ms:8.2f}"
            )
            rows.append({"r0_cm": r0, "v_ms": v, **s, "paper": ref, "ms_per_iter_core": ms})
    print(
        f"\nalpha = {mvm.alpha:.4g}; {a.runs} runs x {a.iterations} iterations, mean of the last "
        f"100; {nlwfs._native.num_threads()} threads, nlwfs kernel tier {cpu['tier']}"
    )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(
                {"alpha": mvm.alpha, "calibration_s": t_cal, "rows": rows, "cpu_features": cpu},
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
