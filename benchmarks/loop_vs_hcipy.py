#!/usr/bin/env python
"""One paper-size closed-loop iteration in hcipy and in nlwfs, side by side, on one core.

A full iteration is: atmosphere (frozen flow, evaluated on the pupil), DM, the g-ODWFS with
photon noise, the MVM, the leaky integrator with clipping, and the Strehl of the residual.
Both loops use ``nlwfs.Config.preset("paper")`` (beta = 1/3, N = 256, 64-pixel pupil images,
848 actuators, 6456 measurements, 1e6 photons, 1 kHz, gain 0.3, leakage 0.003) and the same
reconstructor: the matrix of ``nlwfs.Mvm.calibrate(sim, seed=0)``.

hcipy loop (timed stage by stage with ``time.perf_counter``, medians over ``--hcipy-iterations``
iterations, default 100, after ``--hcipy-warmup`` untimed ones, default 100: the loop takes ~70
iterations to close, and its Strehl is only a sanity check once closed):

* atmosphere: ``InfiniteAtmosphericLayer`` (Cn^2 from r0 at 550 nm, so that hcipy scales it to
  the 1 um sensing wavelength as ``vs_hcipy.py`` does; L0, wind along x), ``layer.t += dt``
  then ``layer(wf)`` on the pupil wavefront;
* DM: ``hcipy.DeformableMirror`` over a sparse ``hcipy.ModeBasis`` built from nlwfs's own
  influence functions (``sim.dm_phase(e_i)``, nonzero entries only). hcipy's DM applies
  ``exp(2 i k surface)`` (the surface counts twice, as OPD), so each mode is the nlwfs phase
  times ``lambda / (4 pi)``: then ``dm.phase_for(lambda)`` is nlwfs's ``sum c_i f_i`` (checked);
* sensor: the g-ODWFS of ``vs_hcipy.HcipyODWFS`` (one ``FraunhoferPropagator`` to the focal
  plane, four filters, four propagators back to the pupil), fed the residual wavefront; Poisson
  noise with numpy ``rng.poisson(photons * fraction)`` on the valid pixels (nlwfs draws noise
  for those alone too); normalised differences ``(I+ - I-) / (I+ + I-)`` on the valid pixels;
* MVM: numpy ``R @ s`` in float32 (R C-contiguous, OpenBLAS on one thread);
* integrator: ``a = clip((1 - leakage) a - gain R s, +-stroke)`` (hcipy's sign convention,
  ``a = -c`` with nlwfs's coefficients ``c``), applied at the next iteration;
* Strehl: ``|sum E|^2 / |sum A|^2`` of the residual field ``E = A exp(i phi)`` (numpy).

nlwfs loop: ``nlwfs.closed_loop(cfg, mvm, runs=1, seed=0, progress=False)`` with the MVM saved
and reloaded at ``precision="fp32"``, ``"int16"`` and ``"int16-factored"``; ms per iteration is
the slope of the wall time between two iteration counts (``--iterations`` and a third of it),
so the fixed cost of a call (atmosphere creation, workspaces) is not counted.

Side by side: after hcipy's warm-up, the timed part runs in ``--rounds`` rounds (default 5).
A round times ``--hcipy-iterations / --rounds`` hcipy iterations, then one call of each
iteration count for each nlwfs precision. The speed-up of a round is hcipy's median iteration
time in that round over the nlwfs slope measured right after it. The table gives the median of
the rounds' speed-ups and their range, so a change in the machine's speed during the run hits
both loops alike. The ms/iter columns are medians over all hcipy iterations and the median of
the rounds' slopes.

Thread pools (OMP, MKL, OpenBLAS, numexpr, rayon) are set to 1 before numpy, nlwfs or hcipy are
imported. The Strehl of each loop is reported over its last 100 iterations and over the
window of hcipy's last 100 (the same loop age). The two loops use different turbulence
realisations (hcipy's extruded screen and nlwfs's FFT screen), so their Strehls only need to be
in the same range.

Usage::

    python benchmarks/loop_vs_hcipy.py                          # r0 = 0.1 m, v = 5 m/s
    python benchmarks/loop_vs_hcipy.py --r0 0.2 --wind 10 --json loop_vs_hcipy.json
    python benchmarks/loop_vs_hcipy.py --iterations 900 --hcipy-iterations 200 --rounds 10
"""

from __future__ import annotations

import os

_THREAD_VARS = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "NUMEXPR_MAX_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "RAYON_NUM_THREADS",
)
for _v in _THREAD_VARS:
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import nlwfs  # noqa: E402
import numpy as np  # noqa: E402

# Beside this file: _common.py (the machine's description) and vs_hcipy.py (the paper's g-ODWFS
# from hcipy propagators).
from _common import cpu_model  # noqa: E402
from nlwfs.cpu import cpu_summary  # noqa: E402
from vs_hcipy import HcipyODWFS  # noqa: E402

STAGES = (
    "atmosphere",
    "DM",
    "Strehl",
    "sensor: propagation",
    "sensor: photon noise",
    "sensor: differences",
    "MVM",
    "integrator",
)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- hcipy loop


def hcipy_dm(hcipy: Any, sim: nlwfs.Simulator, grid: Any, wavelength: float) -> Any:
    """A DeformableMirror whose actuator ``i`` at value ``c`` adds ``c f_i`` rad of phase, with
    ``f_i = sim.dm_phase(e_i)`` (nlwfs's influence functions)."""
    import scipy.sparse

    na, npix = sim.num_actuators, sim.pupil_mask.size
    rows, cols, vals = [], [], []
    e = np.zeros(na, np.float32)
    for i in range(na):
        e[i] = 1.0
        f = sim.dm_phase(e).ravel()
        e[i] = 0.0
        nz = np.flatnonzero(f)
        rows.append(nz)
        cols.append(np.full(nz.size, i))
        vals.append(f[nz])
    # hcipy: phase = 2 * surface * 2 pi / lambda, so surface per unit = f lambda / (4 pi).
    scale = wavelength / (4.0 * np.pi)
    m = scipy.sparse.csc_matrix(
        (np.concatenate(vals) * scale, (np.concatenate(rows), np.concatenate(cols))),
        shape=(npix, na),
    )
    return hcipy.DeformableMirror(hcipy.ModeBasis(m, grid))


class HcipyLoop:
    """The closed loop in hcipy + numpy, one step at a time, with per-stage timings."""

    def __init__(
        self, cfg: nlwfs.Config, sim: nlwfs.Simulator, r: np.ndarray, seed: int = 0
    ) -> None:
        import hcipy

        self.hcipy = hcipy
        self.cfg = cfg
        self.wfs = HcipyODWFS(cfg)
        self.wl = cfg.wavelength_m
        grid = self.wfs.pupil_grid
        self.grid = grid
        self.pupil_wf = hcipy.Wavefront(self.wfs.aperture, self.wl)
        self.sum_amp = float(np.sum(self.wfs.aperture))
        self.p0 = float(self.pupil_wf.total_power)
        t = time.perf_counter()
        cn2 = hcipy.Cn_squared_from_fried_parameter(cfg.r0_m, cfg.r0_wavelength_m)
        th = np.deg2rad(cfg.wind_direction_deg)
        vel = cfg.wind_ms * np.array([np.cos(th), np.sin(th)])
        self.layer = hcipy.InfiniteAtmosphericLayer(
            grid, cn2, L0=cfg.outer_scale_m, velocity=vel, seed=seed
        )
        self.t_layer_s = time.perf_counter() - t
        t = time.perf_counter()
        self.dm = hcipy_dm(hcipy, sim, grid, self.wl)
        self.t_dm_build_s = time.perf_counter() - t
        self.valid_flat = np.flatnonzero(self.wfs.valid.ravel())
        self.r = np.ascontiguousarray(r, dtype=np.float32)
        self.a = np.zeros(sim.num_actuators)
        self.dt = 1.0 / cfg.loop_hz
        self.gain, self.leak = cfg.gain, cfg.leakage
        self.stroke = cfg.stroke_limit_rad
        self.photons = cfg.photons
        self.rng = np.random.default_rng(seed)
        self.clipped = 0
        self.k = 0

    def images(self, wf: Any) -> np.ndarray:
        """The four pupil images on the valid pixels, fractions of the input light,
        ``(4, n_valid)`` (as ``HcipyODWFS.pupil_images``, from a wavefront)."""
        hc, w = self.hcipy, self.wfs
        wf_f = w.to_focal.forward(wf)
        out = np.empty((4, self.valid_flat.size))
        for k, t in enumerate(w.filters):
            img = w.to_pupil.backward(hc.Wavefront(wf_f.electric_field * t, self.wl)).power
            out[k] = np.asarray(img)[self.valid_flat] / self.p0
        return out

    @staticmethod
    def differences(img: np.ndarray) -> np.ndarray:
        """Normalised differences, x then y, 0 where no light."""
        ip, im = img[0::2], img[1::2]
        tot = ip + im
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(tot > 0, (ip - im) / tot, 0.0)
        return s.ravel()

    def step(self) -> tuple[float, list[float]]:
        """One iteration; returns (Strehl, stage times in s)."""
        t0 = time.perf_counter()
        if self.k > 0:
            self.layer.t += self.dt
        wf = self.layer(self.pupil_wf)
        t1 = time.perf_counter()
        self.dm.actuators = self.a
        wf = self.dm(wf)
        t2 = time.perf_counter()
        strehl = float(np.abs(np.sum(wf.electric_field)) ** 2 / self.sum_amp**2)
        t3 = time.perf_counter()
        img = self.images(wf)
        t4 = time.perf_counter()
        counts = self.rng.poisson(self.photons * img).astype(np.float64)
        t5 = time.perf_counter()
        s = self.differences(counts)
        t6 = time.perf_counter()
        c_hat = self.r @ s.astype(np.float32)
        t7 = time.perf_counter()
        a = (1.0 - self.leak) * self.a - self.gain * c_hat
        self.clipped += int(np.count_nonzero(np.abs(a) > self.stroke))
        self.a = np.clip(a, -self.stroke, self.stroke)
        t8 = time.perf_counter()
        self.k += 1
        ts = [t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5, t7 - t6, t8 - t7]
        return strehl, ts


def hcipy_checks(loop: HcipyLoop, sim: nlwfs.Simulator, mvm: nlwfs.Mvm) -> dict[str, float]:
    """Conventions: DM phase, noiseless measurement and the MVM against nlwfs."""
    rng = np.random.default_rng(7)
    c = rng.normal(0, 0.2, sim.num_actuators)
    loop.dm.actuators = c
    ph_hc = np.asarray(loop.dm.phase_for(loop.wl)).reshape(sim.pupil_mask.shape)
    ph_nl = sim.dm_phase(c.astype(np.float32))
    dm_rel = float(np.abs(ph_hc - ph_nl).max() / np.abs(ph_nl).max())
    # The sensor fed the DM's output wavefront against nlwfs's measure_phase of its phase.
    wf = loop.dm(loop.hcipy.Wavefront(loop.wfs.aperture, loop.wl))
    ph = ph_hc
    ph_rms = float(ph[sim.pupil_mask].std())
    s_hc = loop.differences(loop.images(wf))
    s_nl = sim.to_vector(sim.measure_phase(ph.astype(np.float32)))
    meas_rms = float(np.sqrt(np.mean((s_hc - s_nl) ** 2)))
    # Valid-pixel order (x then y, row-major) against nlwfs's to_vector.
    m = sim.measure_phase(ph.astype(np.float32))
    order_ok = bool(
        np.array_equal(
            sim.to_vector(m), np.concatenate([m[0][sim.valid_mask], m[1][sim.valid_mask]])
        )
    )
    c_np = loop.r @ s_nl
    c_nl = mvm.reconstruct(s_nl)
    mvm_rel = float(np.linalg.norm(c_np - c_nl) / np.linalg.norm(c_nl))
    loop.dm.actuators = np.zeros(sim.num_actuators)
    return {
        "dm_phase_max_rel_diff": dm_rel,
        "check_phase_rms_rad": ph_rms,
        "measurement_rms_diff_noiseless": meas_rms,
        "vector_order_matches": order_ok,
        "mvm_numpy_vs_nlwfs_rel_diff": mvm_rel,
    }


def hcipy_summary(
    loop: HcipyLoop, strehl: list[float], times: list[list[float]], warmup: int
) -> dict[str, Any]:
    t = np.array(times)
    tot = t.sum(axis=1)
    st = np.array(strehl)
    return {
        "stage_median_ms": {n: 1e3 * float(np.median(t[:, i])) for i, n in enumerate(STAGES)},
        "stage_mean_ms": {n: 1e3 * float(np.mean(t[:, i])) for i, n in enumerate(STAGES)},
        "total_median_ms": 1e3 * float(np.median(tot)),
        "total_mean_ms": 1e3 * float(np.mean(tot)),
        "total_p90_ms": 1e3 * float(np.percentile(tot, 90)),
        "warmup": warmup,
        "iterations": len(times),
        "strehl": st.tolist(),
        "strehl_last100_pct": 100 * float(st[-100:].mean()),
        "last": min(100, st.size),
        "clipped": loop.clipped,
    }


def hcipy_steps(
    loop: HcipyLoop, n: int, strehl: list[float], times: list[list[float]] | None
) -> None:
    """``n`` hcipy iterations; their Strehls appended to ``strehl`` and, unless ``times`` is
    None, their stage times to ``times``."""
    for _ in range(n):
        s, ts = loop.step()
        strehl.append(s)
        if times is not None:
            times.append(ts)
        if len(strehl) % 25 == 0:
            log(f"  hcipy iteration {len(strehl)}, Strehl {100 * s:.1f} %")


# ----------------------------------------------------------------------------- nlwfs loop


def nlwfs_walls(
    cfg: nlwfs.Config, mvm: nlwfs.Mvm, counts: tuple[int, int], flip: bool
) -> tuple[dict[int, float], Any]:
    """One timed ``closed_loop`` call per iteration count (in reverse order when ``flip``, so
    that a drift in load hits both counts alike over the rounds); the walls and the result of
    the longer call."""
    walls, res = {}, None
    for n in counts[::-1] if flip else counts:
        c = cfg.replace(iterations=n)
        t = time.perf_counter()
        r = nlwfs.closed_loop(c, mvm, runs=1, seed=0, progress=False)
        walls[n] = time.perf_counter() - t
        if n == counts[1]:
            res = r
    return walls, res


def nlwfs_summary(
    mvm: nlwfs.Mvm,
    counts: tuple[int, int],
    walls: list[dict[int, float]],
    res: Any,
    window: tuple[int, int],
) -> dict[str, Any]:
    """ms per iteration: the median over the rounds of the slope of wall time between the two
    iteration counts; the Strehl over the last 100 iterations and over ``window`` (hcipy's
    last 100, for a like-for-like look at a loop of the same age)."""
    lo, hi = counts
    slopes = [(w[hi] - w[lo]) / (hi - lo) for w in walls]
    slope = float(np.median(slopes))
    w_hi = float(np.median([w[hi] for w in walls]))
    st = res.strehl[0]
    return {
        "precision": mvm.precision,
        "counts": list(counts),
        "wall_s": {str(n): [w[n] for w in walls] for n in counts},
        "round_ms_per_iteration": [1e3 * x for x in slopes],
        "ms_per_iteration": 1e3 * slope,
        "fixed_cost_ms": 1e3 * (w_hi - slope * hi),
        "ms_per_iteration_plain": 1e3 * w_hi / hi,
        "strehl_last100_pct": 100 * float(st[-100:].mean()),
        "last": min(100, st.size),
        "strehl_window": list(window),
        "strehl_window_pct": (
            100 * float(st[window[0] : window[1]].mean()) if window[1] <= st.size else None
        ),
        "strehl": st.tolist(),
        "clipped": int(res.clipped[0]),
    }


# ----------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iterations", type=int, default=600, help="nlwfs loop length (and 1/3 of it)")
    ap.add_argument("--hcipy-iterations", type=int, default=100, help="timed hcipy iterations")
    ap.add_argument(
        "--hcipy-warmup",
        type=int,
        default=100,
        help="untimed first hcipy iterations (the loop takes ~70 to close)",
    )
    ap.add_argument(
        "--rounds",
        type=int,
        default=5,
        help="rounds of (hcipy iterations, nlwfs calls) for the side-by-side speed-up",
    )
    ap.add_argument("--r0", type=float, default=0.1, help="r0 at 550 nm (m)")
    ap.add_argument("--wind", type=float, default=None, help="wind speed (m/s; preset: 5)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args()
    if args.iterations < 6 or args.rounds < 1 or args.hcipy_iterations < args.rounds:
        ap.error("--iterations must be >= 6, --rounds >= 1 and --hcipy-iterations >= --rounds")

    import hcipy

    t_start = time.perf_counter()
    load_before = os.getloadavg()
    over: dict[str, Any] = {"r0_m": args.r0}
    if args.wind is not None:
        over["wind_ms"] = args.wind
    cfg = nlwfs.Config.preset("paper", **over)
    sim = nlwfs.Simulator(cfg)
    log(f"{sim}; calibrating the MVM (one thread)...")
    t = time.perf_counter()
    mvm = nlwfs.Mvm.calibrate(sim, seed=0)
    t_cal = time.perf_counter() - t
    r = mvm.matrix
    log(f"  alpha = {mvm.alpha:.4g}, R {r.shape} {r.dtype}, {t_cal:.1f} s")

    # -- hcipy ----------------------------------------------------------------------------------
    log("building the hcipy loop (InfiniteAtmosphericLayer, DM from nlwfs influence functions)")
    loop = HcipyLoop(cfg, sim, r, seed=args.seed)
    log(
        f"  layer {loop.t_layer_s:.1f} s, DM {loop.t_dm_build_s:.1f} s "
        f"({loop.dm.influence_functions.transformation_matrix.nnz} nonzeros)"
    )
    checks = hcipy_checks(loop, sim, mvm)
    log(f"  checks: {checks}")
    log(f"hcipy loop: {args.hcipy_warmup} warm-up iterations")
    hc_strehl: list[float] = []
    hc_times: list[list[float]] = []
    hcipy_steps(loop, args.hcipy_warmup, hc_strehl, None)

    # -- side by side: rounds of hcipy iterations and nlwfs calls ---------------------------------
    n_hc = args.hcipy_warmup + args.hcipy_iterations
    window = (max(0, n_hc - 100), n_hc)
    counts = (max(1, args.iterations // 3), args.iterations)
    precs = ("fp32", "int16", "int16-factored")
    per_round = [args.hcipy_iterations // args.rounds] * args.rounds
    per_round[-1] += args.hcipy_iterations - sum(per_round)
    hc_round_ms: list[float] = []
    walls: dict[str, list[dict[int, float]]] = {p: [] for p in precs}
    last: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "mvm.safetensors")
        mvm.save(path)
        mvms = {p: nlwfs.Mvm.load(path, precision=p, threads=1) for p in precs}
        for k, n_k in enumerate(per_round):
            log(
                f"round {k + 1}/{args.rounds}: {n_k} hcipy iterations, then nlwfs "
                f"({counts[0]}, {counts[1]}) iterations at each precision"
            )
            first = len(hc_times)
            hcipy_steps(loop, n_k, hc_strehl, hc_times)
            hc_round_ms.append(1e3 * float(np.median(np.sum(hc_times[first:], axis=1))))
            for p in precs:
                w, last[p] = nlwfs_walls(cfg, mvms[p], counts, flip=k % 2 == 1)
                walls[p].append(w)
        hc = hcipy_summary(loop, hc_strehl, hc_times, args.hcipy_warmup)
        hc["round_total_median_ms"] = hc_round_ms
        nl = {p: nlwfs_summary(mvms[p], counts, walls[p], last[p], window) for p in precs}
    for v in nl.values():
        r = [h / t for h, t in zip(hc_round_ms, v["round_ms_per_iteration"], strict=True)]
        v["round_speedup"] = r
        v["speedup_median"] = float(np.median(r))
    load_after = os.getloadavg()
    threads = int(nlwfs._native.num_threads())
    cpu = nlwfs.cpu_features()

    # -- report ---------------------------------------------------------------------------------
    print(
        f"closed loop, paper preset: nlwfs {nlwfs.__version__} vs hcipy {hcipy.__version__} "
        f"(numpy {np.__version__}, python {platform.python_version()})"
    )
    print(
        f"machine: {cpu_summary()}, {os.cpu_count()} cpus, {platform.platform()}; "
        f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after"
    )
    print(
        f"system: N={cfg.pupil_pixels}, n_out={cfg.output_pixels}, beta={cfg.beta:.4g}, "
        f"{sim.num_actuators} actuators, {sim.num_measurements} measurements, "
        f"{cfg.photons:.0e} photons; r0 = {100 * cfg.r0_m:g} cm at 550 nm "
        f"({100 * cfg.r0_sensing_m:.1f} cm at 1 um), L0 = {cfg.outer_scale_m:g} m, "
        f"v = {cfg.wind_ms:g} m/s, {cfg.loop_hz:g} Hz, gain {cfg.gain:g}, "
        f"leakage {cfg.leakage:g}; MVM alpha = {mvm.alpha:.4g}"
    )
    print(
        f"one thread everywhere (rayon {threads}, OpenBLAS/OMP/MKL/numexpr 1); "
        f"hcipy MVM: numpy float32 R @ s"
    )
    print(
        f"checks: hcipy DM phase vs nlwfs dm_phase, max rel diff "
        f"{checks['dm_phase_max_rel_diff']:.1e}; noiseless measurement RMS diff "
        f"{checks['measurement_rms_diff_noiseless']:.1e} (DM shape, "
        f"{checks['check_phase_rms_rad']:.2f} rad RMS); numpy R @ s vs Mvm.reconstruct rel "
        f"{checks['mvm_numpy_vs_nlwfs_rel_diff']:.1e}"
    )
    print()
    w = 28
    print(
        f"hcipy iteration, stage by stage ({hc['iterations']} timed after {hc['warmup']} warm-up)"
    )
    print(f"{'stage':<{w}} {'median ms':>10} {'mean ms':>10}")
    for n in STAGES:
        print(f"{n:<{w}} {hc['stage_median_ms'][n]:>10.3f} {hc['stage_mean_ms'][n]:>10.3f}")
    sum_med = sum(hc["stage_median_ms"].values())
    print(f"{'sum of stage medians':<{w}} {sum_med:>10.3f}")
    tot_name = "total (median of sums)"
    print(f"{tot_name:<{w}} {hc['total_median_ms']:>10.3f} {hc['total_mean_ms']:>10.3f}")
    print()
    t_hc = hc["total_median_ms"]
    win = f"S% {window[0]}-{window[1]}"
    head = f"loop (nlwfs tier {cpu['tier']})"
    print(
        f"{head:<{w}} {'ms/iter':>10} {'vs hcipy':>10} {'range':>13} {'S% last100':>11} "
        f"{win:>11} {'clipped':>8}"
    )
    print(
        f"{'hcipy + numpy':<{w}} {t_hc:>10.3f} {1.0:>10.1f} {'':>13} "
        f"{hc['strehl_last100_pct']:>11.1f} {hc['strehl_last100_pct']:>11.1f} "
        f"{hc['clipped']:>8d}"
    )
    for prec, v in nl.items():
        name = f"nlwfs closed_loop, {prec}"
        sw = v["strehl_window_pct"]
        sw_txt = "-" if sw is None else f"{sw:.1f}"
        rng = f"{min(v['round_speedup']):.1f}-{max(v['round_speedup']):.1f}"
        print(
            f"{name:<{w}} {v['ms_per_iteration']:>10.3f} {v['speedup_median']:>10.1f} "
            f"{rng:>13} {v['strehl_last100_pct']:>11.1f} {sw_txt:>11} {v['clipped']:>8d}"
        )
    print(
        f"(hcipy: median per-iteration wall time; nlwfs: median over {args.rounds} rounds of the "
        f"slope of wall time between {counts[0]} and {counts[1]} iterations, fixed cost per "
        f"call {nl['fp32']['fixed_cost_ms']:.0f} ms (fp32); vs hcipy: median and range of the "
        f"rounds' speed-ups, each hcipy's median in the round over the nlwfs slope right after "
        f"it; hcipy per round: " + ", ".join(f"{x:.1f}" for x in hc_round_ms) + " ms)"
    )
    print(
        f"(Strehl: mean over the last {hc['last']} iterations of hcipy's {hc['warmup']} + "
        f"{hc['iterations']} and of nlwfs's {nl['fp32']['counts'][1]}, and over iterations "
        f"{window[0]}-{window[1]} of each; different turbulence realisations)"
    )
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")

    if args.json:
        out = {
            "versions": {
                "nlwfs": nlwfs.__version__,
                "hcipy": hcipy.__version__,
                "numpy": np.__version__,
                "python": platform.python_version(),
            },
            "machine": {
                "cpu_model": cpu_model(),
                "cpus": os.cpu_count(),
                "platform": platform.platform(),
                "loadavg_before": list(load_before),
                "loadavg_after": list(load_after),
                "cpu_features": cpu,
                "kernel_tier": cpu["tier"],
            },
            "config": cfg.to_dict(),
            "mvm": {"alpha": mvm.alpha, "calibration_s": t_cal, "hcipy_dtype": "float32"},
            "checks": checks,
            "hcipy": {
                **hc,
                "layer_build_s": loop.t_layer_s,
                "dm_build_s": loop.t_dm_build_s,
            },
            "nlwfs": nl,
            "speedup": {p: v["speedup_median"] for p, v in nl.items()},
        }
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
