#!/usr/bin/env python
"""Single-frame (batch 1) latency of the CNN+MVM reconstructor: nlwfs against PyTorch and
ONNX Runtime on the same exported weights, 1 and 2 threads, interleaved in one process.

Every contender computes the full estimate ``c_hat = R s + CNN(s)`` for one ``(2, n, n)``
frame of normalised differences (``R s`` on the valid-pixel vector, gathered from the frame
inside the timed call):

* ``nlwfs fp32`` / ``nlwfs int8``: ``nlwfs.Reconstructor.load(model, mvm=...,
  precision=..., threads=...).reconstruct(frame)`` (the public Python API, input checks
  included); int8 is skipped with a note while the Rust int8 CNN path is not built; with the
  MVM loaded at ``precision="int16"`` and ``"int16-factored"`` too (the factored form runs on
  the worker thread with 2 threads, overlapped with the CNN);
* ``torch eager``: the folded network (``nlwfs_train.model.FoldedCNN``) + ``torch.mv``;
* ``torch jit``: ``torch.jit.trace`` + ``torch.jit.freeze`` of the folded network + ``torch.mv``;
* ``ORT fp32``: the exported ``.onnx`` in ONNX Runtime + ``torch.mv``;
* ``ORT int8``: that model quantised by ``onnxruntime.quantization.quantize_static`` (QDQ,
  int8 activations and per-channel int8 weights, MinMax calibration on simulated frames)
  + ``torch.mv``, and + numpy ``R @ v`` (``ORT int8 + numpy``: numpy's BLAS is the faster MVM
  where PyTorch's MKL is slow, e.g. on AMD CPUs).

The MVM alone is timed too: numpy ``R @ v``, ``torch.mv`` and ``nlwfs.Reconstructor.from_mvm``.
PyTorch threads (``torch.set_num_threads``), ORT ``intra_op_num_threads``, the numpy BLAS
threads (through OpenBLAS's own setter) and nlwfs ``threads`` are set per contender.

Timing: ``time.perf_counter_ns`` around each call; the contenders run in rounds (a block of
calls each, in a shuffled order per round, a few untimed calls at the start of each block), so
that the noise of a shared machine hits them alike; the frames cycle through a pool of
simulated measurements (coefficients N(0, 0.3^2) rad, 1e6 photons). The garbage collector is
off while timing. Accuracy: relative RMS difference from the fp32 PyTorch eager estimate.

Usage::

    python benchmarks/latency.py --preset quick               # builds an untrained model
    python benchmarks/latency.py --preset paper --calls 2000  # n = 64, M = 848
    python benchmarks/latency.py --model models/x.safetensors --mvm mvm.safetensors
    python benchmarks/latency.py --quick-check                # smoke run, < 1 minute

Writes a JSON file of all numbers (``--out``, default
``benchmarks/results/latency_<preset>.json``) and a latency histogram PNG beside it.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import random
import shutil
import sys
import tempfile
import time
import warnings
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


# ----------------------------------------------------------------------------- machine


def machine_info() -> dict[str, Any]:
    import onnxruntime as ort
    import torch

    info = _common.machine_info({"torch": torch.__version__, "onnxruntime": ort.__version__})
    info["torch_mkldnn"] = bool(torch.backends.mkldnn.is_available())
    return info


BlasThreads = _common.BlasThreads
cpu_model = _common.cpu_model


# ----------------------------------------------------------------------------- model


def build_model(preset: str, workdir: Path, log: Callable[[str], None]) -> tuple[Path, Path]:
    """An untrained, seeded cnn+mvm export of ``preset`` (the tests' recipe): a 64-sample
    dataset, the MVM calibrated on it, ``ReconstructorCNN(n, M, seed=0)`` exported with ONNX.
    Files already in ``workdir`` are reused."""
    model_path = workdir / "cnn_mvm.safetensors"
    mvm_path = workdir / "mvm.safetensors"
    onnx_path = workdir / "cnn_mvm.onnx"
    if model_path.exists() and mvm_path.exists() and onnx_path.exists():
        log(f"reusing the model in {workdir}")
        return model_path, mvm_path
    from nlwfs import dataset
    from nlwfs_train.data import TrainingData
    from nlwfs_train.export import export_model
    from nlwfs_train.model import ReconstructorCNN
    from nlwfs_train.mvm import load_mvm

    workdir.mkdir(parents=True, exist_ok=True)
    cfg = nlwfs.Config.preset(preset)
    sim = nlwfs.Simulator(cfg)
    t0 = time.perf_counter()
    ds = dataset.generate(cfg, 64, workdir / "set.zarr", seed=3, progress=False, overwrite=True)
    log(f"  dataset: 64 samples in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    mvm = nlwfs.Mvm.calibrate(sim, seed=0, n_val=200)
    mvm.save(mvm_path)
    log(f"  MVM calibrated (alpha {mvm.alpha:.3g}) in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    data = TrainingData(ds, "cnn+mvm", mvm=load_mvm(str(mvm_path)))
    net = ReconstructorCNN(cfg.output_pixels, sim.num_actuators, seed=0)
    export_model(net, data, model_path, onnx_path=onnx_path, eps=0.01, calibration_samples=64)
    if not onnx_path.exists():
        raise RuntimeError(f"ONNX export to {onnx_path} failed")
    log(f"  exported the untrained network in {time.perf_counter() - t0:.1f} s")
    return model_path, mvm_path


def find_onnx(model_path: Path, workdir: Path, tensors: dict, n: int, log) -> Path:
    """The ``.onnx`` beside the model (same stem, or ``*.onnx`` of the same name), else an
    export of the same tensors into ``workdir``."""
    for cand in (model_path.with_suffix(".onnx"), model_path.parent / "model.onnx"):
        if cand.exists():
            return cand
    from nlwfs_train.export import export_onnx

    out = workdir / (model_path.stem + ".onnx")
    log(f"no .onnx beside {model_path}: exporting the same tensors to {out}")
    export_onnx(tensors, n, out)
    return out


def quantize_int8(fp32: Path, out: Path, frames: np.ndarray, log) -> dict[str, Any]:
    """Static QDQ quantisation (int8 activations, per-channel int8 weights, MinMax) on
    ``frames``; the graph is pre-processed (shape inference, ORT optimisation) first."""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    class Reader(CalibrationDataReader):
        def __init__(self, x: np.ndarray) -> None:
            self._it = iter([{"measurements": x[i : i + 1]} for i in range(len(x))])

        def get_next(self):
            return next(self._it, None)

    src = fp32
    pre = out.with_name(out.stem + "_pre.onnx")
    info: dict[str, Any] = {
        "format": "QDQ",
        "activation_type": "QInt8",
        "weight_type": "QInt8",
        "per_channel": True,
        "calibrate_method": "MinMax",
        "calibration_frames": len(frames),
    }
    try:
        from onnxruntime.quantization.shape_inference import quant_pre_process

        quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=True)
        src = pre
        info["pre_process"] = True
    except Exception as e:  # pre-processing only helps; quantise the raw graph instead
        log(f"  (quant_pre_process failed: {type(e).__name__}: {e}; quantising the raw graph)")
        info["pre_process"] = f"failed: {type(e).__name__}: {e}"
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        quantize_static(
            str(src),
            str(out),
            Reader(np.ascontiguousarray(frames, np.float32)),
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
            calibrate_method=CalibrationMethod.MinMax,
        )
    info["seconds"] = round(time.perf_counter() - t0, 2)
    return info


# ----------------------------------------------------------------------------- contenders


@dataclass
class Contender:
    name: str
    group: str  # "cnn+mvm" or "mvm"
    threads: int
    fn: Callable[[int], np.ndarray]  # frame index -> estimate (M,)
    setup: Callable[[], None] = lambda: None  # thread settings, run before each block
    note: str = ""
    times_ns: list[int] = field(default_factory=list)
    cpu_ns: list[int] = field(default_factory=list)  # process CPU time (all threads) per call
    accuracy: dict[str, float] = field(default_factory=dict)

    @property
    def key(self) -> str:
        return f"{self.name} [{self.threads}t]"


def rel_rms(got: np.ndarray, ref: np.ndarray, scale: np.ndarray | None = None) -> float:
    d = np.asarray(got, np.float64) - np.asarray(ref, np.float64)
    s = np.asarray(ref if scale is None else scale, np.float64)
    den = float(np.mean(s**2))
    return float(np.sqrt(np.mean(d**2) / den)) if den > 0 else float("nan")


def make_contenders(ctx: dict[str, Any], notes: list[str]) -> list[Contender]:
    import onnxruntime as ort
    import torch

    frames: np.ndarray = ctx["frames"]  # (P, 2, n, n) float32
    net = ctx["torch_net"]
    jit_net = ctx["jit_net"]
    idx = ctx["valid_index"]  # flat indices of the valid pixels into a (2, n, n) frame
    r_np: np.ndarray = ctx["R"]
    r_t = torch.from_numpy(r_np)
    idx_t = torch.from_numpy(idx)
    x_t = [torch.from_numpy(f[None]) for f in frames]  # (1, 2, n, n) views, no copies
    x_np = [np.ascontiguousarray(f[None]) for f in frames]
    flat_np = [f.reshape(-1) for f in frames]
    blas: BlasThreads = ctx["blas"]

    def torch_threads(t: int) -> Callable[[], None]:
        return lambda: torch.set_num_threads(t)

    def torch_mvm(i: int) -> torch.Tensor:
        return torch.mv(r_t, torch.index_select(x_t[i].reshape(-1), 0, idx_t))

    def np_mvm(i: int) -> np.ndarray:
        return r_np @ flat_np[i][idx]

    def blas_threads(t: int) -> Callable[[], None]:
        return lambda: blas(t)

    blas_note = "" if blas.ok else "BLAS threads not set (default pool)"

    out: list[Contender] = []
    for t in THREADS:
        # -- nlwfs ---------------------------------------------------------------------------
        variants = [
            ("fp32", ctx["mvm"], "nlwfs fp32"),
            ("int8", ctx["mvm"], "nlwfs int8"),
            ("int8", ctx["mvm_int16"], "nlwfs int8 (MVM int16)"),
            ("int8", ctx["mvm_factored"], "nlwfs int8 (MVM int16-factored)"),
        ]
        for prec, mvm_v, label in variants:
            try:
                rec = nlwfs.Reconstructor.load(
                    ctx["model_path"], mvm=mvm_v, precision=prec, threads=t
                )
                rec.reconstruct(frames[0])
            except ValueError as e:
                if prec == "int8":
                    msg = f"nlwfs int8, {t} thread(s): skipped ({e})"
                    if msg not in notes:
                        notes.append(msg)
                    continue
                raise
            out.append(
                Contender(
                    label,
                    "cnn+mvm",
                    t,
                    lambda i, rec=rec: rec.reconstruct(frames[i]),
                )
            )

        # -- PyTorch -------------------------------------------------------------------------
        def eager(i: int, net=net) -> np.ndarray:
            with torch.inference_mode():
                return (net(x_t[i])[0] + torch_mvm(i)).numpy()

        def jit(i: int, jn=jit_net) -> np.ndarray:
            with torch.inference_mode():
                return (jn(x_t[i])[0] + torch_mvm(i)).numpy()

        out.append(Contender("torch eager + mv", "cnn+mvm", t, eager, torch_threads(t)))
        out.append(Contender("torch jit + mv", "cnn+mvm", t, jit, torch_threads(t)))

        # -- ONNX Runtime --------------------------------------------------------------------
        for label, path in (
            ("ORT fp32 + mv", ctx["onnx_fp32"]),
            ("ORT int8 + mv", ctx["onnx_int8"]),
        ):
            if path is None:
                continue
            so = ort.SessionOptions()
            so.intra_op_num_threads = t
            so.inter_op_num_threads = 1
            so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            so.log_severity_level = 3
            if ctx["no_spin"]:
                so.add_session_config_entry("session.intra_op.allow_spinning", "0")
            sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])

            def run_ort(i: int, sess=sess) -> np.ndarray:
                y = sess.run(["coefficients"], {"measurements": x_np[i]})[0][0]
                with torch.inference_mode():
                    return y + torch_mvm(i).numpy()

            out.append(Contender(label, "cnn+mvm", t, run_ort, torch_threads(t)))
            if label.startswith("ORT int8"):
                # The same ORT int8 network with numpy's R @ v, where numpy's BLAS beats
                # torch.mv (OpenBLAS vs MKL on AMD CPUs, for one).
                def run_ort_np(i: int, sess=sess) -> np.ndarray:
                    y = sess.run(["coefficients"], {"measurements": x_np[i]})[0][0]
                    return y + np_mvm(i)

                out.append(
                    Contender(
                        "ORT int8 + numpy", "cnn+mvm", t, run_ort_np, blas_threads(t), blas_note
                    )
                )

        # -- the MVM alone -------------------------------------------------------------------
        only = nlwfs.Reconstructor.from_mvm(ctx["mvm"], threads=t)
        out.append(
            Contender("nlwfs MVM", "mvm", t, lambda i, only=only: only.reconstruct(frames[i]))
        )

        def tmv(i: int) -> np.ndarray:
            with torch.inference_mode():
                return torch_mvm(i).numpy()

        out.append(Contender("numpy R @ v", "mvm", t, np_mvm, blas_threads(t), blas_note))
        out.append(Contender("torch.mv", "mvm", t, tmv, torch_threads(t)))
    return out


# ----------------------------------------------------------------------------- timing


def run_rounds(
    contenders: list[Contender],
    pool: int,
    calls: int,
    block: int,
    warmup: int,
    log: Callable[[str], None],
    budget_s: float | None = None,
    seed: int = 0,
    settle_s: float = 0.0,
) -> tuple[float, int, int]:
    """``calls`` timed calls per contender, in rounds of ``block`` calls each (shuffled order
    per round, ``warmup`` untimed calls at the start of every block, ``settle_s`` seconds of
    sleep before each block); stops after the round that passes ``budget_s`` seconds.
    Returns (seconds, rounds run, rounds planned)."""
    rng = random.Random(seed)
    # Global warm-up: allocations, lazy initialisation, oneDNN primitive caches.
    for c in contenders:
        c.setup()
        for i in range(max(2 * warmup, 5)):
            c.fn(i % pool)
    rounds = -(-calls // block)
    frame = 0
    t_start = time.perf_counter()
    pc = time.perf_counter_ns
    cpu = time.process_time_ns
    gc.collect()
    gc.disable()
    try:
        for r in range(rounds):
            order = contenders[:]
            rng.shuffle(order)
            k = min(block, calls - r * block)
            for c in order:
                # Let the thread pools of the previous contender go idle first: OpenBLAS and
                # OpenMP workers spin for a while after a call, and on a
                # 2-core machine they take the core of the next contender's second thread.
                time.sleep(settle_s)
                c.setup()
                for _ in range(warmup):
                    c.fn(frame % pool)
                    frame += 1
                ts, cs = c.times_ns, c.cpu_ns
                fn = c.fn
                for _ in range(k):
                    i = frame % pool
                    frame += 1
                    c0 = cpu()
                    t0 = pc()
                    fn(i)
                    t1 = pc()
                    cs.append(cpu() - c0)
                    ts.append(t1 - t0)
            elapsed = time.perf_counter() - t_start
            if r == 0 or (r + 1) % max(1, rounds // 5) == 0:
                log(f"  round {r + 1}/{rounds} ({elapsed:.0f} s)")
            if budget_s is not None and elapsed > budget_s and r + 1 < rounds:
                log(f"  time budget of {budget_s:g} s reached: stopping after round {r + 1}")
                return elapsed, r + 1, rounds
    finally:
        gc.enable()
    return time.perf_counter() - t_start, rounds, rounds


def stats(ns: list[int], cpu_ns: list[int]) -> dict[str, float]:
    a = np.asarray(ns, np.float64) / 1e3
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    cpu = np.asarray(cpu_ns, np.float64) / 1e3
    return {
        "calls": int(a.size),
        "p50_us": float(p50),
        "p99_us": float(p99),
        "p99.9_us": float(p999),
        "mean_us": float(a.mean()),
        "min_us": float(a.min()),
        "max_us": float(a.max()),
        "cpu_p50_us": float(np.median(cpu)),
        "cpu_mean_us": float(cpu.mean()),
    }


def histogram_png(contenders: list[Contender], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    all_us = np.concatenate([np.asarray(c.times_ns) / 1e3 for c in contenders])
    lo, hi = max(all_us.min() * 0.8, 0.1), all_us.max() * 1.25
    bins = np.geomspace(lo, hi, 120)
    groups = [("cnn+mvm", "CNN+MVM, batch 1"), ("mvm", "MVM alone")]
    fig, axes = plt.subplots(
        len(groups), len(THREADS), figsize=(13, 8.5), sharex=True, squeeze=False
    )
    names = sorted({c.name for c in contenders})
    colours = {nm: plt.cm.tab10(i % 10) for i, nm in enumerate(names)}
    for gi, (g, gname) in enumerate(groups):
        for ti, t in enumerate(THREADS):
            ax = axes[gi][ti]
            for c in contenders:
                if c.group != g or c.threads != t:
                    continue
                us = np.asarray(c.times_ns) / 1e3
                p50 = float(np.median(us))
                ax.hist(
                    us,
                    bins=bins,
                    histtype="step",
                    lw=1.4,
                    color=colours[c.name],
                    label=f"{c.name}  (p50 {p50:,.0f} us)",
                )
                ax.axvline(p50, color=colours[c.name], lw=0.6, ls=":")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_title(f"{gname}, {t} thread{'s' if t > 1 else ''}", fontsize=10)
            ax.legend(fontsize=7.5, loc="upper right")
            ax.grid(alpha=0.3, which="both")
            if gi == len(groups) - 1:
                ax.set_xlabel("latency per call [us]")
            if ti == 0:
                ax.set_ylabel("calls")
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_argument_group("model (either --model and --mvm, or --preset)")
    src.add_argument("--model", type=Path, help="exported cnn+mvm .safetensors (nlwfs train)")
    src.add_argument("--mvm", type=Path, help="the nlwfs.Mvm file the model was trained with")
    src.add_argument("--onnx", type=Path, help="its .onnx (default: beside --model, or exported)")
    src.add_argument(
        "--preset", choices=("quick", "paper"), help="build an untrained model of this preset"
    )
    ap.add_argument("--workdir", type=Path, help="keep/reuse built files here (default: temp)")
    ap.add_argument("--calls", type=int, default=2000, help="timed calls per contender")
    ap.add_argument("--block", type=int, default=50, help="calls per contender per round")
    ap.add_argument("--warmup", type=int, default=5, help="untimed calls per block")
    ap.add_argument(
        "--budget-s", type=float, help="stop after the round that passes this many seconds"
    )
    ap.add_argument("--pool", type=int, default=64, help="distinct frames cycled through")
    ap.add_argument(
        "--settle",
        type=float,
        default=0.3,
        help="seconds of sleep before each block, so that the previous contender's spinning "
        "thread pools (OpenBLAS, OpenMP, ONNX Runtime) are idle (default 0.3)",
    )
    ap.add_argument("--calib-frames", type=int, default=256, help="ORT int8 calibration frames")
    ap.add_argument("--no-int8-ort", action="store_true", help="skip ONNX Runtime int8")
    ap.add_argument(
        "--no-spin",
        action="store_true",
        help="idle worker threads block instead of spinning: OMP_WAIT_POLICY=PASSIVE for "
        "PyTorch, session.intra_op.allow_spinning=0 for ORT (helps 2 threads on a busy machine)",
    )
    ap.add_argument("--out", type=Path, help="JSON path (PNG beside it)")
    ap.add_argument("--quick-check", action="store_true", help="tiny smoke run (< 1 minute)")
    args = ap.parse_args(argv)

    if args.quick_check:
        args.preset = args.preset or "quick"
        args.calls, args.block, args.warmup, args.settle = 40, 20, 2, 0.0
        args.budget_s = 15.0 if args.budget_s is None else args.budget_s
        args.pool, args.calib_frames = 16, 16
    if (args.model is None) == (args.preset is None):
        ap.error("give either --model and --mvm, or --preset (or --quick-check)")
    if args.model is not None and args.mvm is None:
        ap.error("--model needs --mvm (the MVM it was trained with)")
    if args.calls < 1 or args.block < 1 or args.pool < 1:
        ap.error("--calls, --block and --pool must be >= 1")

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    t_all = time.perf_counter()
    if args.no_spin:  # read by libgomp when torch loads it
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    import onnxruntime as ort  # noqa: F401  (fail early)
    import torch
    from nlwfs_train.export import load_exported
    from nlwfs_train.model import FoldedCNN

    tmp = None
    if args.workdir is not None:
        workdir = args.workdir
        workdir.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.mkdtemp(prefix="nlwfs-latency-")
        workdir = Path(tmp)
    try:
        return _run(args, workdir, log, t_all, torch, load_exported, FoldedCNN)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def _run(args, workdir: Path, log, t_all, torch, load_exported, FoldedCNN) -> int:
    info = machine_info()
    if args.preset is not None:
        log(f"building an untrained {args.preset} cnn+mvm model in {workdir}")
        t0 = time.perf_counter()
        model_path, mvm_path = build_model(args.preset, workdir, log)
        build_s = time.perf_counter() - t0
        onnx_fp32 = model_path.with_suffix(".onnx")
        label = args.preset
    else:
        model_path, mvm_path, build_s, onnx_fp32, label = args.model, args.mvm, 0.0, None, "model"

    tensors, meta = load_exported(model_path)
    if meta.get("mode") != "cnn+mvm":
        raise SystemExit(f"{model_path} is a {meta.get('mode')!r} model; this needs cnn+mvm")
    cfg = nlwfs.Config.from_json(meta["config"])
    sim = nlwfs.Simulator(cfg)
    mvm = nlwfs.Mvm.load(mvm_path)
    n, m_modes = cfg.output_pixels, sim.num_actuators
    if args.model is not None:
        onnx_fp32 = args.onnx or find_onnx(model_path, workdir, tensors, n, log)
    if args.quick_check:
        label = "quick-check"
    if args.no_spin:
        label += "_nospin"
    if args.out is not None:
        out_json = Path(args.out)
    elif args.quick_check:  # a smoke run leaves benchmarks/results alone
        out_json = Path(tempfile.gettempdir()) / "nlwfs_latency_quick-check.json"
    else:
        out_json = HERE / "results" / f"latency_{label}.json"
    out_json.parent.mkdir(parents=True, exist_ok=True)

    # -- frames --------------------------------------------------------------------------------
    rng = np.random.default_rng(2020)
    coeffs = rng.normal(0.0, 0.3, (args.pool, m_modes))
    frames = np.ascontiguousarray(sim.measure_batch(coeffs, photons=1e6, seed=11), np.float32)
    calib = None
    if not args.no_int8_ort:
        cc = rng.normal(0.0, 0.3, (args.calib_frames, m_modes))
        calib = sim.measure_batch(cc, photons=1e6, seed=12)

    # The valid-pixel gather as flat indices into a frame, checked against sim.to_vector.
    probe = np.arange(2 * n * n, dtype=np.float32).reshape(2, n, n)
    valid_index = np.rint(sim.to_vector(probe)).astype(np.int64)
    assert np.array_equal(frames[0].reshape(-1)[valid_index], sim.to_vector(frames[0]))
    r_mat = np.ascontiguousarray(mvm.matrix, np.float32)

    # -- PyTorch models ------------------------------------------------------------------------
    net = FoldedCNN(tensors).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # jit is deprecated in favour of compile
        x0 = torch.from_numpy(frames[:1])
        jit_net = torch.jit.freeze(torch.jit.trace(net, x0).eval())
        for _ in range(3):
            jit_net(x0)  # the first calls of a frozen module optimise the graph

    # -- ONNX int8 -----------------------------------------------------------------------------
    onnx_int8, qinfo = None, None
    if not args.no_int8_ort:
        onnx_int8 = workdir / f"{model_path.stem}_int8_qdq.onnx"
        log(f"quantising {onnx_fp32.name} (static QDQ int8, {len(calib)} frames)")
        qinfo = quantize_int8(Path(onnx_fp32), onnx_int8, calib, log)

    # -- references (fp32 PyTorch eager, float64 MVM) ------------------------------------------
    with torch.inference_mode():
        ref_cnn = net(torch.from_numpy(frames)).numpy().astype(np.float64)
    ref_mvm = sim.to_vector(frames).astype(np.float64) @ r_mat.astype(np.float64).T
    ref_full = ref_mvm + ref_cnn

    blas = BlasThreads()
    notes: list[str] = []
    if not blas.ok:
        notes.append(blas.note)
    ctx = {
        "frames": frames,
        "torch_net": net,
        "jit_net": jit_net,
        "valid_index": valid_index,
        "R": r_mat,
        "blas": blas,
        "model_path": model_path,
        "mvm": mvm,
        "mvm_int16": nlwfs.Mvm.load(mvm_path, precision="int16"),
        "mvm_factored": nlwfs.Mvm.load(mvm_path, precision="int16-factored"),
        "onnx_fp32": onnx_fp32,
        "onnx_int8": onnx_int8,
        "no_spin": args.no_spin,
    }
    contenders = make_contenders(ctx, notes)
    for c in contenders:
        c.setup()
        got = np.stack([np.asarray(c.fn(i), np.float64) for i in range(len(frames))])
        if c.group == "cnn+mvm":
            c.accuracy = {
                "rel_rms_vs_torch_fp32": rel_rms(got, ref_full),
                "rel_rms_of_cnn_term": rel_rms(got, ref_full, scale=ref_cnn),
            }
        else:
            c.accuracy = {"rel_rms_vs_float64_mvm": rel_rms(got, ref_mvm)}
        if not np.all(np.isfinite(got)):
            raise RuntimeError(f"{c.key} gave non-finite values")

    log(
        f"timing {len(contenders)} contenders x {args.calls} calls (rounds of {args.block}, "
        f"{len(frames)} frames cycled)"
    )
    timing_s, rounds_run, rounds_planned = run_rounds(
        contenders,
        len(frames),
        args.calls,
        args.block,
        args.warmup,
        log,
        args.budget_s,
        settle_s=args.settle,
    )
    if rounds_run < rounds_planned:
        notes.append(
            f"time budget ({args.budget_s:g} s) reached: {rounds_run} of {rounds_planned} "
            f"rounds, {len(contenders[0].times_ns)} calls per contender"
        )

    # -- report --------------------------------------------------------------------------------
    rows = []
    for c in contenders:
        st = stats(c.times_ns, c.cpu_ns)
        rows.append({"name": c.name, "group": c.group, "threads": c.threads, **st, **c.accuracy})
        if c.note:
            rows[-1]["note"] = c.note
    try:
        load_end = list(os.getloadavg())
    except OSError:
        load_end = None
    info["load_average_end"] = load_end

    def p50(name: str, t: int) -> float | None:
        for r in rows:
            if r["name"] == name and r["threads"] == t:
                return r["p50_us"]
        return None

    ratios = {}
    for t in THREADS:
        best = min(
            (r["p50_us"], r["name"])
            for r in rows
            if r["group"] == "cnn+mvm" and r["name"].startswith("nlwfs") and r["threads"] == t
        )
        ort8 = p50("ORT int8 + mv", t)
        ort8np = p50("ORT int8 + numpy", t)
        ratios[f"{t}t"] = {
            "nlwfs_best": best[1],
            "nlwfs_best_p50_us": best[0],
            "ort_int8_p50_us": ort8,
            "speedup_vs_ort_int8": (ort8 / best[0]) if ort8 else None,
            "ort_int8_numpy_p50_us": ort8np,
            "speedup_vs_ort_int8_numpy": (ort8np / best[0]) if ort8np else None,
            "speedup_vs_torch_eager": (p50("torch eager + mv", t) or 0) / best[0],
        }

    title = (
        f"nlwfs latency, {label}: n = {n} (input 2x{n}x{n}), M = {m_modes} modes, "
        f"{sim.num_measurements} measurements; batch 1; {info['cpu_model']}, "
        f"{info['cpus']} cpus"
    )
    print(title)
    print(f"nlwfs: {cpu_summary()}")
    print(
        f"nlwfs {nlwfs.__version__}, torch {torch.__version__}, onnxruntime "
        f"{info['versions']['onnxruntime']}, numpy {np.__version__}; "
        f"{len(contenders[0].times_ns)} calls per "
        f"contender, interleaved in rounds of {args.block}; load average "
        f"{_fmt_load(info['load_average_start'])} -> {_fmt_load(load_end)}"
    )
    for g, gname in (("cnn+mvm", "CNN+MVM estimate R s + CNN(s)"), ("mvm", "MVM alone R s")):
        print()
        acc = "rel.err (CNN term)" if g == "cnn+mvm" else "rel.err"
        print(
            f"{gname:<32} {'thr':>3} {'p50':>9} {'p99':>9} {'p99.9':>9} {'mean':>9} "
            f"{'cpu p50':>9}  {'x p50':>6}  {acc}"
        )
        base = {t: p50("nlwfs fp32" if g == "cnn+mvm" else "nlwfs MVM", t) for t in THREADS}
        for t in THREADS:
            for r in rows:
                if r["group"] != g or r["threads"] != t:
                    continue
                if g == "cnn+mvm":
                    a = f"{r['rel_rms_vs_torch_fp32']:.1e} ({r['rel_rms_of_cnn_term']:.1e})"
                else:
                    a = f"{r['rel_rms_vs_float64_mvm']:.1e}"
                rel = r["p50_us"] / base[t] if base[t] else float("nan")
                print(
                    f"{r['name']:<32} {t:>3} {r['p50_us']:>9,.1f} {r['p99_us']:>9,.1f} "
                    f"{r['p99.9_us']:>9,.1f} {r['mean_us']:>9,.1f} {r['cpu_p50_us']:>9,.1f}  "
                    f"{rel:>6.2f}  {a}"
                )
    print(
        "\n(us per call, wall clock; 'cpu p50': process CPU time per call, all threads, spinning "
        "included;\n 'x p50': p50 relative to nlwfs fp32 / nlwfs MVM at that thread count)"
    )
    for t in THREADS:
        q = ratios[f"{t}t"]
        s8 = q["speedup_vs_ort_int8"]
        s8t = f"{s8:.1f}x" if s8 else "n/a"
        s8n = q["speedup_vs_ort_int8_numpy"]
        s8nt = f"{s8n:.1f}x" if s8n else "n/a"
        print(
            f"{t} thread(s): best nlwfs CNN+MVM ({q['nlwfs_best']}, kernel tier "
            f"{info['kernel_tier']}) p50 "
            f"{q['nlwfs_best_p50_us']:,.1f} us; vs ORT int8 + torch.mv {s8t}, "
            f"vs ORT int8 + numpy {s8nt}, vs torch eager + mv "
            f"{q['speedup_vs_torch_eager']:.1f}x"
        )
    for note in notes:
        print(f"note: {note}")

    result = {
        "benchmark": "latency",
        "label": label,
        "model": {
            "path": str(model_path) if args.model is not None else None,
            "mvm_path": str(mvm_path) if args.model is not None else None,
            "untrained_seeded_build": args.preset is not None,
            "build_s": round(build_s, 2),
            "n": n,
            "num_modes": m_modes,
            "num_measurements": sim.num_measurements,
            "config_hash": meta.get("config_hash"),
            "preset": cfg.name if hasattr(cfg, "name") else None,
            "mvm_alpha": mvm.alpha,
        },
        "machine": info,
        "settings": {
            "calls_requested": args.calls,
            "calls": len(contenders[0].times_ns),
            "budget_s": args.budget_s,
            "rounds": [rounds_run, rounds_planned],
            "block": args.block,
            "settle_s": args.settle,
            "warmup_per_block": args.warmup,
            "frame_pool": len(frames),
            "frames": "sim.measure_batch, coefficients N(0, 0.3^2) rad, 1e6 photons, seed 11",
            "threads": list(THREADS),
            "gc_disabled_while_timing": True,
            "ort_session": "CPUExecutionProvider, intra_op = threads, inter_op 1, sequential, "
            "ORT_ENABLE_ALL",
            "torch_jit": "torch.jit.freeze(torch.jit.trace(FoldedCNN))",
            "mvm_input": "valid-pixel gather of the frame inside each timed call",
            "numpy_blas_threads": blas.note,
            "no_spin": args.no_spin,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "ort_int8": qinfo,
        },
        "results": rows,
        "summary": ratios,
        "notes": notes,
        "timing_s": round(timing_s, 1),
        "total_s": round(time.perf_counter() - t_all, 1),
    }
    with open(out_json, "w") as f:
        json.dump(result, f, indent=2)
    png = out_json.with_suffix(".png")
    histogram_png(contenders, png, title)
    print(f"\nwrote {out_json} and {png.name} (total {result['total_s']:.0f} s)")

    if args.quick_check:
        _check(rows, out_json, png)
        print("quick check: OK")
    return 0


def _fmt_load(load: list[float] | None) -> str:
    return "?" if not load else "/".join(f"{x:.1f}" for x in load)


def _check(rows: list[dict], out_json: Path, png: Path) -> None:
    """Sanity of a smoke run: every contender timed, fp32 ones agree with PyTorch."""
    names = {(r["name"], r["threads"]) for r in rows}
    for t in THREADS:
        for want in (
            "nlwfs fp32",
            "torch eager + mv",
            "torch jit + mv",
            "ORT fp32 + mv",
            "nlwfs MVM",
            "numpy R @ v",
            "torch.mv",
        ):
            assert (want, t) in names, (want, t)
    for r in rows:
        assert r["calls"] > 0 and 0 < r["p50_us"] <= r["p99_us"] <= r["p99.9_us"], r
        if r["name"] in ("nlwfs fp32", "torch jit + mv", "ORT fp32 + mv"):
            assert r["rel_rms_vs_torch_fp32"] < 1e-4, r
        if r["group"] == "mvm":
            assert r["rel_rms_vs_float64_mvm"] < 1e-4, r
    assert json.loads(out_json.read_text())["results"]
    assert png.stat().st_size > 1000


if __name__ == "__main__":
    sys.exit(main())
