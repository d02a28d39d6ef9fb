"""Dataset generation throughput: where the time goes (draws, simulation, storage).

    .venv/bin/python benchmarks/dataset_throughput.py                  # paper preset, 2000 samples
    .venv/bin/python benchmarks/dataset_throughput.py --samples 4096 --workers 1 2 3
    .venv/bin/python benchmarks/dataset_throughput.py --preset quick --json out.json

Reports, for the chosen config with photon noise on:
- draws: ``random_coefficients`` alone (one generator per sample, GIL held);
- simulation: ``Simulator.measure_batch`` alone, one chunk at a time, all cores;
- storage: writing precomputed chunks to zarr with each codec (time, size on disk);
- end to end: ``nlwfs.dataset.generate`` for each worker count (and a process pool),
  with the extrapolated time for the paper's 80,000 samples.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import nlwfs
import numpy as np
import zarr
from nlwfs import dataset as D
from nlwfs.cpu import cpu_summary
from zarr.codecs import BloscCodec, ZstdCodec


def _rate(n: int, dt: float) -> str:
    return f"{n / dt:8.0f} samples/s  ({dt:6.2f} s; 80,000 in {80_000 * dt / n:6.0f} s)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--chunk-size", type=int, default=None)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--process", action="store_true", help="also time a process pool")
    ap.add_argument("--dir", default=None, help="scratch directory (default: a temporary one)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    cfg = nlwfs.Config.preset(args.preset)
    sim = nlwfs.Simulator(cfg)
    n = args.samples
    cs = args.chunk_size or D._auto_chunk_size(cfg)
    res: dict[str, object] = {
        "preset": args.preset,
        "samples": n,
        "chunk_size": cs,
        "cpus": os.cpu_count(),
        "loadavg_before": os.getloadavg(),
        "nlwfs": nlwfs.__version__,
        "zarr": zarr.__version__,
        "cpu_features": nlwfs.cpu_features(),
    }
    print(
        f"{sim}; {n} samples, chunks of {cs}, {os.cpu_count()} CPUs, load {os.getloadavg()}; "
        f"{cpu_summary()}"
    )
    scratch = Path(args.dir or tempfile.mkdtemp(prefix="nlwfs-bench-"))
    scratch.mkdir(parents=True, exist_ok=True)
    try:
        # 1. draws
        t = time.perf_counter()
        sigma, coeffs = D.random_coefficients(sim.num_actuators, np.arange(n), 0)
        dt = time.perf_counter() - t
        res["draws_s"] = dt
        print(f"draws       {_rate(n, dt)}")

        # 2. simulation only, chunk by chunk
        sim.measure_batch(coeffs[:8], photons=cfg.photons, seed=0)
        meas = np.empty((n, 2, cfg.output_pixels, cfg.output_pixels), np.float32)
        t = time.perf_counter()
        for a in range(0, n, cs):
            meas[a : a + cs] = sim.measure_batch(
                coeffs[a : a + cs], photons=cfg.photons, seed=0, first_index=a
            )
        dt = time.perf_counter() - t
        res["simulate_s"] = dt
        print(f"simulate    {_rate(n, dt)}")

        # 3. storage only: the same sharded layout, per codec
        codecs = {
            "blosc-lz4-shuffle": BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"),
            "zstd-1": ZstdCodec(level=1),
            "zstd-3": ZstdCodec(level=3),
            "none": None,
        }
        res["storage"] = {}
        raw = meas.nbytes + coeffs.nbytes
        for name, codec in codecs.items():
            p = scratch / f"store-{name}.zarr"
            g = zarr.open_group(p, mode="w")
            arrays = {}
            for key, data in (("measurements", meas), ("coefficients", coeffs)):
                inner = D._inner(cs, int(np.prod(data.shape[1:])) * 4)
                arrays[key] = g.create_array(
                    key,
                    shape=data.shape,
                    dtype="float32",
                    chunks=(inner, *data.shape[1:]),
                    shards=(cs, *data.shape[1:]),
                    compressors=codec,
                    fill_value=0.0,
                )
            t = time.perf_counter()
            for a in range(0, n, cs):
                for key, data in (("measurements", meas), ("coefficients", coeffs)):
                    arrays[key][a : a + cs] = data[a : a + cs]
                    D._fsync_tree(p / key / "c" / str(a // cs))
            dt = time.perf_counter() - t
            size = D._dir_bytes(p)
            t = time.perf_counter()
            back = arrays["measurements"][:]
            dt_read = time.perf_counter() - t
            assert np.array_equal(back, meas)
            res["storage"][name] = {"write_s": dt, "read_s": dt_read, "bytes": size, "raw": raw}
            print(
                f"store {name:18s} write {_rate(n, dt)}; {size / raw:5.1%} of raw "
                f"({raw / 2**20:.0f} MiB); full read {raw / 2**20 / dt_read:6.0f} MiB/s"
            )
            shutil.rmtree(p)

        # 4. end to end
        runs = [("thread", w) for w in args.workers]
        if args.process:
            runs.append(("process", 2))
        res["generate"] = {}
        for executor, w in runs:
            p = scratch / f"gen-{executor}-{w}.zarr"
            t = time.perf_counter()
            ds = D.generate(
                cfg,
                n,
                p,
                workers=w,
                chunk_size=cs,
                progress=False,
                executor=executor,
                overwrite=True,
            )
            dt = time.perf_counter() - t
            assert np.array_equal(ds.measurements[:cs], meas[:cs])
            res["generate"][f"{executor}-{w}"] = dt
            print(f"generate {executor:7s} workers={w}  {_rate(n, dt)}")
            shutil.rmtree(p)
        res["loadavg_after"] = os.getloadavg()
        print(f"load after {os.getloadavg()}")
    finally:
        if args.dir is None:
            shutil.rmtree(scratch, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
