#!/usr/bin/env python
"""Batch-1 apply latency of the paper-size MVM ``c = R s`` (R: 848 x 6456 float32) in nlwfs
(fp32 / int16 / int8 storage, 1 and 2 threads) against numpy ``R @ s`` and ``torch.mv``, side by
side in one process, with the memory-bandwidth floor of each.

Contenders, all fed the same valid-pixel measurement vectors (6456 float32, x then y):

* ``numpy R @ v``: float32 C-contiguous R; numpy's BLAS threads set at run time (threadpoolctl
  when installed, else OpenBLAS's own ``*_set_num_threads`` through ctypes);
* ``torch.mv``: on the same R (``torch.from_numpy``, no copy), ``torch.set_num_threads(t)``;
* ``nlwfs fp32 / int16 / int8``: ``nlwfs.Mvm.load(path, precision=p, threads=t).reconstruct(v)``
  (the public Python API, input checks included); ``nlwfs int16-factored`` (one thread): the
  factored form ``G^-1 (A^T s)``, its floors computed at the int16 buffer's bandwidth.

Timing: ``time.perf_counter_ns`` around each call, the garbage collector off; the contenders run
in rounds (a block of calls each, in an order shuffled per round by a seeded RNG, a few untimed
calls at the start of every block) so that the noise of a shared machine hits all of them
alike; the inputs cycle through a pool of 64 simulated measurements (DM coefficients
N(0, 0.1^2) rad, 1e6 photons). Accuracy: relative RMS difference from numpy's fp32 result over
the pool.

Bandwidth floor: the weight bytes over a streaming-read bandwidth. This script measures numpy's
own read bandwidth on one thread (``np.add.reduce`` over int32 and int64 views of buffers of the
three weight sizes, median time per pass, the faster view). The Rust bench
``cargo bench -p nlwfs-core --bench mvm -- stream_read`` measures the floor at 1 and 2 threads
with AVX-512 loads; run it with ``NLWFS_STREAM_JSON=path`` and pass ``--stream-json path`` here
to get those columns too.

Usage::

    python benchmarks/mvm_apply.py --calls 2000
    NLWFS_STREAM_JSON=/tmp/stream.json cargo bench -p nlwfs-core --bench mvm -- stream_read
    python benchmarks/mvm_apply.py --calls 2000 --stream-json /tmp/stream.json --json out.json
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import random
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import _common  # benchmarks/_common.py, beside this file
import nlwfs
import numpy as np
from nlwfs.cpu import cpu_summary

HERE = Path(__file__).resolve().parent
THREADS = (1, 2)
PRECISIONS = ("fp32", "int16", "int8")
BYTES_PER_WEIGHT = {"fp32": 4, "int16": 2, "int8": 1}
ROW_PAD = 64  # nlwfs pads each stored row to a multiple of 64 elements (mvm/kernels.rs)
PERCENTILES = (1, 5, 10, 25, 50, 75, 90, 95, 99, 99.9)


# ----------------------------------------------------------------------------- machine


def machine_info() -> dict[str, Any]:
    import torch

    info = _common.machine_info({"torch": torch.__version__})
    info["torch_parallel_info"] = torch.__config__.parallel_info()
    return info


BlasThreads = _common.BlasThreads
loadavg = _common.loadavg


# ----------------------------------------------------------------------------- bandwidth


def numpy_read_bandwidth(
    sizes: dict[str, int], passes: int, rounds: int = 5
) -> dict[str, dict[str, Any]]:
    """One-thread read bandwidth of numpy: ``np.add.reduce`` (in the view's own dtype, so no
    conversion) over int32 and int64 views of a buffer of each size filled with random bytes;
    median time per pass over ``passes`` passes in ``rounds`` interleaved rounds; the faster
    view gives the bandwidth."""
    rng = np.random.default_rng(0)
    bufs = {k: rng.integers(0, 256, size=n, dtype=np.uint8) for k, n in sizes.items()}
    views = [np.int32, np.int64]
    times: dict[tuple[str, str], list[int]] = {
        (k, np.dtype(d).name): [] for k in sizes for d in views
    }
    per = max(1, passes // rounds)
    pc = time.perf_counter_ns
    for _ in range(rounds):
        for k, b in bufs.items():
            for d in views:
                a = b.view(d)
                red = np.add.reduce
                for _ in range(3):
                    red(a, dtype=d)
                ts = times[(k, np.dtype(d).name)]
                for _ in range(per):
                    t0 = pc()
                    red(a, dtype=d)
                    ts.append(pc() - t0)
    out = {}
    for k, n in sizes.items():
        med = {d: float(np.median(times[(k, d)])) / 1e3 for d in ("int32", "int64")}
        best = min(med, key=med.get)
        out[k] = {
            "bytes": n,
            "p50_us_per_pass": med,
            "view": best,
            "gb_per_s": n / (med[best] * 1e3),
            "passes": len(times[(k, best)]),
        }
    return out


def load_stream_json(path: Path) -> dict[str, Any]:
    """The Rust ``stream_read`` results (``NLWFS_STREAM_JSON``): GB/s at p50 per (weight label,
    threads, alternate)."""
    doc = json.loads(Path(path).read_text())
    gbs = {}
    for r in doc["results"]:
        gbs[(r["label"], int(r["threads"]), bool(r["alternate"]))] = float(r["gb_per_s_p50"])
    return {"doc": doc, "gbs": gbs}


# ----------------------------------------------------------------------------- contenders


@dataclass
class Contender:
    name: str
    threads: int
    precision: str  # of the stored weights: fp32 / int16 / int8
    weight_bytes: int
    fn: Callable[[int], Any]  # pool index -> result (n_act,)
    setup: Callable[[], None] = lambda: None  # thread settings, run before each block
    note: str = ""
    times_ns: list[int] = field(default_factory=list)
    accuracy: dict[str, float] = field(default_factory=dict)

    @property
    def key(self) -> str:
        return f"{self.name} [{self.threads}t]"


def rel_rms(got: np.ndarray, ref: np.ndarray) -> float:
    d = np.asarray(got, np.float64) - np.asarray(ref, np.float64)
    den = float(np.mean(np.asarray(ref, np.float64) ** 2))
    return float(np.sqrt(np.mean(d**2) / den)) if den > 0 else float("nan")


def run_rounds(
    contenders: list[Contender],
    pool: int,
    calls: int,
    block: int,
    warmup: int,
    seed: int,
    log: Callable[[str], None],
) -> tuple[float, int]:
    """``calls`` timed calls per contender, in rounds of ``block`` calls each (order shuffled
    per round by ``random.Random(seed)``, ``warmup`` untimed calls at the start of every
    block). Returns (seconds, rounds)."""
    rng = random.Random(seed)
    for c in contenders:  # global warm-up: thread pools, lazy initialisation, caches
        c.setup()
        for i in range(max(2 * warmup, 10)):
            c.fn(i % pool)
    rounds = -(-calls // block)
    frame = 0
    pc = time.perf_counter_ns
    t_start = time.perf_counter()
    gc.collect()
    gc.disable()
    try:
        for r in range(rounds):
            order = contenders[:]
            rng.shuffle(order)
            k = min(block, calls - r * block)
            for c in order:
                c.setup()
                fn = c.fn
                for _ in range(warmup):
                    fn(frame % pool)
                    frame += 1
                ts = c.times_ns
                for _ in range(k):
                    i = frame % pool
                    frame += 1
                    t0 = pc()
                    fn(i)
                    t1 = pc()
                    ts.append(t1 - t0)
            if r == 0 or (r + 1) % max(1, rounds // 5) == 0:
                log(f"  round {r + 1}/{rounds} ({time.perf_counter() - t_start:.0f} s)")
    finally:
        gc.enable()
    return time.perf_counter() - t_start, rounds


def stats(ns: list[int]) -> dict[str, Any]:
    a = np.asarray(ns, np.float64) / 1e3
    pct = np.percentile(a, PERCENTILES)
    return {
        "calls": int(a.size),
        "p50_us": float(np.median(a)),
        "p99_us": float(np.percentile(a, 99)),
        "mean_us": float(a.mean()),
        "std_us": float(a.std()),
        "min_us": float(a.min()),
        "max_us": float(a.max()),
        "percentiles_us": {str(p): float(v) for p, v in zip(PERCENTILES, pct, strict=True)},
    }


def input_path_check(mvm: nlwfs.Mvm, maps: np.ndarray, vecs: np.ndarray, n: int) -> dict:
    """Median cost of ``reconstruct`` given the (2, m, m) map and given the valid-pixel vector
    (fp32, 1 thread), interleaved: the benchmark feeds every contender the vector."""
    t = {"map": [], "vector": []}
    pc = time.perf_counter_ns
    for j in range(n):
        i = j % len(vecs)
        for kind, x in (("map", maps[i]), ("vector", vecs[i])):
            t0 = pc()
            mvm.reconstruct(x)
            t[kind].append(pc() - t0)
    return {k: float(np.median(v)) / 1e3 for k, v in t.items()}


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=2000, help="timed calls per contender")
    ap.add_argument("--block", type=int, default=50, help="calls per contender per round")
    ap.add_argument("--warmup", type=int, default=5, help="untimed calls per block")
    ap.add_argument("--pool", type=int, default=64, help="distinct measurement vectors cycled")
    ap.add_argument("--seed", type=int, default=0, help="seed of the round order")
    ap.add_argument(
        "--bw-passes", type=int, default=200, help="numpy read-bandwidth passes per size and view"
    )
    ap.add_argument(
        "--stream-json",
        type=Path,
        help="results of the Rust stream_read bench (NLWFS_STREAM_JSON) for the 1/2-thread floor",
    )
    ap.add_argument(
        "--json",
        type=Path,
        default=HERE / "results" / "mvm_apply.json",
        help="output JSON (default: benchmarks/results/mvm_apply.json)",
    )
    ap.add_argument("--raw-times", action="store_true", help="store every timed call in the JSON")
    ap.add_argument(
        "--no-spin",
        action="store_true",
        help="OMP_WAIT_POLICY=PASSIVE for PyTorch's OpenMP pool (idle threads block instead of "
        "spinning; matters for 2 threads on a busy machine)",
    )
    args = ap.parse_args(argv)
    if min(args.calls, args.block, args.pool, args.bw_passes) < 1 or args.warmup < 0:
        ap.error("--calls, --block, --pool and --bw-passes must be >= 1, --warmup >= 0")

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    if args.no_spin:  # read by libgomp when torch loads it
        if "torch" in sys.modules:
            ap.error("--no-spin must be set before torch is imported")
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    with tempfile.TemporaryDirectory(prefix="nlwfs-mvm-apply-") as tmp:
        return _run(args, Path(tmp), log)


def _run(args: argparse.Namespace, tmp: Path, log: Callable[[str], None]) -> int:
    import torch

    t_all = time.perf_counter()
    info = machine_info()
    stream = load_stream_json(args.stream_json) if args.stream_json else None

    # -- calibration ---------------------------------------------------------------------------
    cfg = nlwfs.Config.preset("paper", beta=1 / 3)
    sim = nlwfs.Simulator(cfg)
    t0 = time.perf_counter()
    mvm = nlwfs.Mvm.calibrate(sim, seed=0)
    calib_s = time.perf_counter() - t0
    path = tmp / "mvm.safetensors"
    mvm.save(path)
    n_act, n_meas = sim.num_actuators, sim.num_measurements
    log(f"calibrated {mvm!r} in {calib_s:.1f} s")

    # -- inputs: valid pixels of the x map, then of the y map ----------------------------------
    rng = np.random.default_rng(2020)
    vm = sim.valid_mask
    maps = np.stack(
        [sim.measure(rng.normal(0.0, 0.1, n_act), photons=1e6, seed=i) for i in range(args.pool)]
    )
    vecs = np.ascontiguousarray(np.stack([np.concatenate([m[0][vm], m[1][vm]]) for m in maps]))
    assert vecs.shape == (args.pool, n_meas) and vecs.dtype == np.float32
    assert np.array_equal(vecs, sim.to_vector(maps)), "valid-pixel gather differs from to_vector"
    rows_v = [vecs[i] for i in range(args.pool)]  # contiguous row views

    r_np = np.ascontiguousarray(mvm.matrix, dtype=np.float32)
    r_t = torch.from_numpy(r_np)
    rows_t = [torch.from_numpy(v) for v in rows_v]
    blas = BlasThreads()
    notes: list[str] = []
    if not blas.ok:
        notes.append(blas.note)

    # -- bandwidth floor (numpy, 1 thread) -----------------------------------------------------
    stride = -(-n_meas // ROW_PAD) * ROW_PAD
    nl_bytes = {p: n_act * stride * BYTES_PER_WEIGHT[p] for p in PRECISIONS}
    log("numpy read bandwidth (1 thread) ...")
    bw_before = numpy_read_bandwidth(nl_bytes, args.bw_passes)

    # -- contenders ----------------------------------------------------------------------------
    contenders: list[Contender] = []
    for t in THREADS:

        def np_mv(i: int) -> np.ndarray:
            return r_np @ rows_v[i]

        def t_mv(i: int) -> np.ndarray:
            return torch.mv(r_t, rows_t[i]).numpy()

        contenders.append(
            Contender(
                "numpy R @ v",
                t,
                "fp32",
                r_np.nbytes,
                np_mv,
                lambda t=t: blas(t),
                "" if blas.ok else "BLAS threads not set (default pool)",
            )
        )
        contenders.append(
            Contender(
                "torch.mv", t, "fp32", r_np.nbytes, t_mv, lambda t=t: torch.set_num_threads(t)
            )
        )
        for p in PRECISIONS:
            m = nlwfs.Mvm.load(path, precision=p, threads=t)
            assert m.precision == p, (m.precision, p)
            contenders.append(
                Contender(
                    f"nlwfs {p}",
                    t,
                    p,
                    nl_bytes[p],
                    lambda i, m=m: m.reconstruct(rows_v[i]),
                )
            )
        if t == 1:
            # The factored form G^-1 (A^T s) (one thread); its floors use int16's bandwidth.
            mf = nlwfs.Mvm.load(path, precision="int16-factored")
            contenders.append(
                Contender(
                    "nlwfs int16-factored",
                    1,
                    "int16",
                    mf.weight_bytes,
                    lambda i, m=mf: m.reconstruct(rows_v[i]),
                )
            )

    # -- accuracy vs numpy fp32 (1 thread) and float64 -----------------------------------------
    blas(1)
    ref32 = np.stack([r_np @ v for v in rows_v])
    ref64 = vecs.astype(np.float64) @ r_np.astype(np.float64).T
    for c in contenders:
        c.setup()
        got = np.stack([np.asarray(c.fn(i), np.float64) for i in range(args.pool)])
        if got.shape != (args.pool, n_act) or not np.all(np.isfinite(got)):
            raise RuntimeError(f"{c.key}: bad result {got.shape}")
        c.accuracy = {
            "rel_rms_vs_numpy_fp32": rel_rms(got, ref32),
            "rel_rms_vs_float64": rel_rms(got, ref64),
        }

    # Which input form is cheaper for nlwfs (the map goes through sim.to_vector first).
    m1 = nlwfs.Mvm.load(path, precision="fp32", threads=1)
    m1.reconstruct(maps[0])  # builds the Simulator that the map path needs, once
    input_cost = input_path_check(m1, maps, vecs, 400)
    del m1

    log(
        f"timing {len(contenders)} contenders x {args.calls} calls (rounds of {args.block}, "
        f"{args.warmup} untimed per block, {args.pool} inputs cycled)"
    )
    timing_s, rounds = run_rounds(
        contenders, args.pool, args.calls, args.block, args.warmup, args.seed, log
    )
    log("numpy read bandwidth again ...")
    bw_after = numpy_read_bandwidth(nl_bytes, args.bw_passes)
    info["load_average_end"] = loadavg()

    # numpy floor: the mean of the two measurements (GB/s)
    bw_np = {p: 0.5 * (bw_before[p]["gb_per_s"] + bw_after[p]["gb_per_s"]) for p in PRECISIONS}

    # -- report --------------------------------------------------------------------------------
    rows = []
    for c in contenders:
        st = stats(c.times_ns)
        b = c.weight_bytes
        floor_np = b / (bw_np[c.precision] * 1e3)
        row: dict[str, Any] = {
            "name": c.name,
            "threads": c.threads,
            "precision": c.precision,
            "weight_bytes": b,
            **st,
            **c.accuracy,
            "floor_numpy_1t_us": floor_np,
        }
        if stream is not None:
            for alt, key in ((False, "floor_rust_us"), (True, "floor_rust_alt_us")):
                g = stream["gbs"].get((c.precision, c.threads, alt))
                row[key] = b / (g * 1e3) if g else None
        if c.note:
            row["note"] = c.note
        if args.raw_times:
            row["times_ns"] = list(c.times_ns)
        rows.append(row)

    def find(name: str, t: int) -> dict[str, Any]:
        return next(r for r in rows if r["name"] == name and r["threads"] == t)

    title = (
        f"MVM apply, batch 1: R {n_act} x {n_meas} (paper preset, beta = 1/3), "
        f"{info['cpu_model']}, {info['cpus']} cpus ({info['caches'].get('L2 cache', '?')} L2, "
        f"{info['caches'].get('L3 cache', '?')} L3)"
    )
    print(title)
    print(f"nlwfs: {cpu_summary()}")
    print(
        f"nlwfs {nlwfs.__version__}, numpy {np.__version__}, torch {torch.__version__}; "
        f"{args.calls} timed calls per contender in {rounds} rounds of {args.block} "
        f"(shuffled, seed {args.seed}); load average {_fmt(info['load_average_start'])} -> "
        f"{_fmt(info['load_average_end'])}"
    )
    print()
    hdr = (
        f"{'contender':<14} {'thr':>3} {'MB':>6} {'p50':>8} {'p99':>8} {'mean':>8} "
        f"{'rel.err':>8} {'np1t fl':>8}"
    )
    if stream is not None:
        hdr += f" {'L3 fl':>8} {'alt fl':>8}"
    print(hdr)
    for t in THREADS:
        for r in rows:
            if r["threads"] != t:
                continue
            line = (
                f"{r['name']:<14} {t:>3} {r['weight_bytes'] / 1e6:>6.2f} {r['p50_us']:>8.1f} "
                f"{r['p99_us']:>8.1f} {r['mean_us']:>8.1f} {r['rel_rms_vs_numpy_fp32']:>8.1e} "
                f"{r['floor_numpy_1t_us']:>8.1f}"
            )
            if stream is not None:
                line += f" {_fmt_us(r.get('floor_rust_us'))} {_fmt_us(r.get('floor_rust_alt_us'))}"
            print(line)
    print(
        "\n(us per call, wall clock. rel.err: relative RMS difference from numpy fp32 (1 thread)"
        " over the input pool.\n np1t fl: weight bytes / numpy's 1-thread read bandwidth "
        "(np.add.reduce), for every row whatever its threads."
    )
    if stream is not None:
        print(
            " L3 fl / alt fl: weight bytes / the Rust stream_read bandwidth at the row's thread "
            "count, fixed pass\n direction (plain streaming) / alternating direction (L2 reuse "
            "between passes, as nlwfs's kernels do).)"
        )
    else:
        print(" Rust 1/2-thread floor: not given (--stream-json).)")
    print("\nnumpy read bandwidth, 1 thread (GB/s, before / after the timing):")
    for p in PRECISIONS:
        print(
            f"  {nl_bytes[p] / 1e6:6.2f} MB ({p} weights): {bw_before[p]['gb_per_s']:5.1f} / "
            f"{bw_after[p]['gb_per_s']:5.1f}  ({bw_before[p]['view']} / {bw_after[p]['view']} "
            "view)"
        )
    if stream is not None:
        print(f"Rust stream_read (GB/s at p50; {args.stream_json}):")
        for p in PRECISIONS:
            cells = []
            for t in THREADS:
                for alt in (False, True):
                    g = stream["gbs"].get((p, t, alt))
                    cells.append(f"{t}t{' alt' if alt else ''} {g:5.1f}" if g else f"{t}t -")
            print(f"  {nl_bytes[p] / 1e6:6.2f} MB ({p}): " + ", ".join(cells))
    print(
        f"\nnlwfs input form (fp32, 1 thread, median of 400): reconstruct(map) "
        f"{input_cost['map']:.1f} us, reconstruct(vector) {input_cost['vector']:.1f} us; "
        "all contenders get the vector"
    )

    # Targets of the issue.
    summary: dict[str, Any] = {}
    for t in THREADS:
        f32 = find("nlwfs fp32", t)["p50_us"]
        npy = find("numpy R @ v", t)["p50_us"]
        tmv = find("torch.mv", t)["p50_us"]
        summary[f"{t}t"] = {
            "nlwfs_fp32_p50_us": f32,
            "numpy_p50_us": npy,
            "torch_mv_p50_us": tmv,
            "fp32_at_least_as_fast_as_both": f32 <= min(npy, tmv),
            "reduced": {},
        }
        print(
            f"{t} thread(s): nlwfs fp32 (kernel tier {info['kernel_tier']}) p50 {f32:.1f} us; "
            f"numpy {npy:.1f} us (nlwfs "
            f"{npy / f32:.2f}x faster), torch.mv {tmv:.1f} us ({tmv / f32:.2f}x)"
        )
        for p in ("int16", "int8"):
            r = find(f"nlwfs {p}", t)
            ok_err = r["rel_rms_vs_numpy_fp32"] <= 1e-3
            ok_t = r["p50_us"] <= 40.0
            summary[f"{t}t"]["reduced"][p] = {
                "p50_us": r["p50_us"],
                "rel_rms": r["rel_rms_vs_numpy_fp32"],
                "within_0.1pct": ok_err,
                "p50_le_40us": ok_t,
            }
            print(
                f"    {p}: p50 {r['p50_us']:.1f} us ({'<=' if ok_t else '>'} 40 us), rel.err "
                f"{r['rel_rms_vs_numpy_fp32']:.1e} ({'within' if ok_err else 'outside'} 0.1 %)"
            )
    for note in notes:
        print(f"note: {note}")

    result = {
        "benchmark": "mvm_apply",
        "mvm": {
            "preset": "paper",
            "beta": 1 / 3,
            "n_act": n_act,
            "n_meas": n_meas,
            "alpha": mvm.alpha,
            "calibration_s": round(calib_s, 2),
            "weight_bytes": {"numpy_torch_fp32": r_np.nbytes, **nl_bytes},
        },
        "machine": info,
        "settings": {
            "calls": args.calls,
            "block": args.block,
            "warmup_per_block": args.warmup,
            "rounds": rounds,
            "round_order_seed": args.seed,
            "pool": args.pool,
            "inputs": "sim.measure(c, photons=1e6, seed=i), c ~ N(0, 0.1^2) rad (rng 2020), "
            "valid pixels of x then y",
            "threads": list(THREADS),
            "gc_disabled_while_timing": True,
            "numpy_blas_threads": blas.note,
            "torch_threads": "torch.set_num_threads(t) before each block",
            "no_spin": args.no_spin,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "nlwfs": "nlwfs.Mvm.load(path, precision=p, threads=t).reconstruct(vector)",
        },
        "bandwidth": {
            "numpy_1t_before": bw_before,
            "numpy_1t_after": bw_after,
            "numpy_1t_gb_per_s_used": bw_np,
            "rust_stream_read": stream["doc"] if stream is not None else None,
        },
        "nlwfs_input_form_p50_us": input_cost,
        "results": rows,
        "summary": summary,
        "notes": notes,
        "timing_s": round(timing_s, 1),
        "total_s": round(time.perf_counter() - t_all, 1),
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.json} (total {result['total_s']:.0f} s)")
    return 0


def _fmt(load: list[float] | None) -> str:
    return "?" if not load else "/".join(f"{x:.2f}" for x in load)


def _fmt_us(v: float | None) -> str:
    return f"{v:>8.1f}" if v is not None else f"{'-':>8}"


if __name__ == "__main__":
    sys.exit(main())
