"""The paper-size hot paths at every kernel tier this CPU has, side by side in one run.

Runs the Rust timing examples once per tier (``NLWFS_ISA=portable``, ``avx2``, ... up to the
CPU's best) in interleaved rounds, so that a shared machine's slow periods hit every tier alike,
and prints the median over the rounds of each number:

* sensor: one noiseless paper-size frame, phase to the four pupil images, one thread
  (``examples/sensor_frames``);
* loop: one closed-loop iteration with the int16-factored MVM, one core, sum of the stage
  medians (``examples/loop_stages``);
* calibration: interaction matrix + Tikhonov sweep, all cores (``examples/mvm_factored``);
* MVM apply, one thread: fp32 and int16 dense ``R s``, factored ``G^-1 (A^T s)``;
* CNN+MVM: the int8 CNN with the factored MVM, 1 and 2 threads, p50 and p99
  (``examples/recon_timing``).

    python benchmarks/tiers.py [--rounds 3] [--tiers portable,avx2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

import nlwfs
from nlwfs.cpu import cpu_summary

ROOT = Path(__file__).resolve().parent.parent
TIERS = ["portable", "avx2", "avx512", "avx512vnni", "amx"]
EXAMPLES = ["sensor_frames", "loop_stages", "mvm_factored", "recon_timing"]


def run(example: str, args: list[str], tier: str) -> str:
    exe = ROOT / "target" / "release" / "examples" / example
    env = dict(os.environ, NLWFS_ISA=tier)
    r = subprocess.run([str(exe), *args], env=env, capture_output=True, text=True, check=True)
    return r.stdout


def measure(tier: str, secs: float) -> dict[str, float]:
    out: dict[str, float] = {}
    s = run("sensor_frames", ["400"], tier)
    out["sensor_us"] = float(re.search(r"median ([\d.]+) us", s).group(1))
    s = run("loop_stages", ["300", "factored"], tier)
    out["loop_us"] = float(re.search(r"total:\s+([\d.]+) us", s).group(1))
    s = run("mvm_factored", [], tier)
    out["calibration_s"] = float(re.search(r"calibrated in ([\d.]+) s", s).group(1))
    for line in s.splitlines():
        m = re.match(r"^(.*?)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+e[-+]?\d+)$", line)
        if not m:
            continue
        name = m.group(1).strip()
        key = {"dense fp32": "mvm_fp32_us", "dense int16": "mvm_int16_us"}.get(name)
        if key is None and name.startswith("factored") and "mvm_factored_us" not in out:
            key = "mvm_factored_us"
        if key:
            out[key] = float(m.group(3))
    for threads in ("1", "2"):
        s = run("recon_timing", [threads, f"{secs:g}"], tier)
        m = re.search(r"p50 ([\d.]+)\s+p99 ([\d.]+)", s)
        out[f"cnn_mvm_{threads}t_p50_us"] = float(m.group(1))
        out[f"cnn_mvm_{threads}t_p99_us"] = float(m.group(2))
    return out


ROWS = [
    ("sensor frame, 1 thread (us)", "sensor_us"),
    ("loop iteration, int16-factored, 1 core (us)", "loop_us"),
    ("calibration + sweep, all cores (s)", "calibration_s"),
    ("MVM fp32, 1 thread, p50 (us)", "mvm_fp32_us"),
    ("MVM int16, 1 thread, p50 (us)", "mvm_int16_us"),
    ("MVM int16-factored, 1 thread, p50 (us)", "mvm_factored_us"),
    ("int8 CNN+MVM, 1 thread, p50 (us)", "cnn_mvm_1t_p50_us"),
    ("int8 CNN+MVM, 1 thread, p99 (us)", "cnn_mvm_1t_p99_us"),
    ("int8 CNN+MVM, 2 threads, p50 (us)", "cnn_mvm_2t_p50_us"),
    ("int8 CNN+MVM, 2 threads, p99 (us)", "cnn_mvm_2t_p99_us"),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--tiers", default=None, help="comma-separated (default: all up to best)")
    ap.add_argument("--recon-seconds", type=float, default=3.0)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    feats = nlwfs.cpu_features()
    best = feats["best"]
    tiers = a.tiers.split(",") if a.tiers else TIERS[: TIERS.index(best) + 1]
    for t in tiers:
        if t not in TIERS:
            sys.exit(f"unknown tier {t!r}: use {', '.join(TIERS)}")
    subprocess.run(
        ["cargo", "build", "-q", "--release", "-p", "nlwfs-core"]
        + [x for e in EXAMPLES for x in ("--example", e)],
        cwd=ROOT,
        check=True,
    )
    print(f"nlwfs {nlwfs.__version__}; {cpu_summary()}; {os.cpu_count()} cpus")
    results: dict[str, list[dict[str, float]]] = {t: [] for t in tiers}
    for r in range(a.rounds):
        for t in tiers:
            print(f"round {r + 1}/{a.rounds}: {t}", file=sys.stderr, flush=True)
            results[t].append(measure(t, a.recon_seconds))
    med = {t: {k: statistics.median(x[k] for x in v) for k in v[0]} for t, v in results.items()}
    missing = [key for _, key in ROWS if any(key not in med[t] for t in tiers)]
    if missing:
        sys.exit(f"could not parse {missing} from the examples' output")
    w = max(len(name) for name, _ in ROWS)
    head = f"median of {a.rounds} rounds"
    print(f"\n{head:<{w}} " + " ".join(f"{t:>10}" for t in tiers))
    for name, key in ROWS:
        print(f"{name:<{w}} " + " ".join(f"{med[t][key]:>10.4g}" for t in tiers))
    if len(tiers) > 1:
        ref = tiers[-1]
        print(f"\ntime relative to {ref}:")
        for name, key in ROWS:
            ratios = " ".join(f"{med[t][key] / med[ref][key]:>10.2f}" for t in tiers)
            print(f"{name:<{w}} {ratios}")
    if a.json:
        Path(a.json).write_text(
            json.dumps(
                {
                    "version": nlwfs.__version__,
                    "cpu_features": feats,
                    "rounds": a.rounds,
                    "median": med,
                    "all": results,
                },
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
