#!/usr/bin/env python
"""nlwfs against an hcipy build of the paper's g-ODWFS: accuracy and speed.

The hcipy sensor is assembled from hcipy's own building blocks (pupil/focal
grids, circular aperture, FraunhoferPropagator, Field filters); hcipy's
built-in ``OpticalDifferentiationWavefrontSensorOptics`` is *not* used because
(0.7.1) it rotates its filters by 45 degrees and lets the pupils overlap.

Conventions matched to nlwfs (see tests/reference_odwfs.py for the spec):

* focal grid: hcipy's own ``make_focal_grid(q=2, num_airy=50)``, which contains the
  origin (pixel centres at ``(j - M/2) / q`` lambda/D, 200 of them; the one at
  u = -50 lambda/D has zero transmission).  nlwfs uses the same grid (199 samples
  with light, one on the axis where H(0) = 1/2).  A half-pixel-shifted grid (no
  sample on the axis) is reported as an extra row to show the size of that
  discretisation choice.
* focal -> output pupil: ``FraunhoferPropagator(output_grid, focal_grid).backward``
  (kernel exp(+2 pi i u x / lambda f)), which gives upright images.  A forward
  propagation focal -> pupil gives images rotated by 180 degrees; the script
  checks once that forward + rot180 equals backward.

Usage::

    python benchmarks/vs_hcipy.py                    # beta = 1/3, 20 DM frames
    python benchmarks/vs_hcipy.py --beta 1 --frames 20 --json out.json

Timings: single-frame calls on one core (OMP/MKL/OpenBLAS/numexpr/rayon threads
set to 1 before numpy/nlwfs are imported); nlwfs batch throughput of
``measure_batch`` on all cores is measured in a fresh subprocess without the
thread limits.
"""

from __future__ import annotations

import os
import sys

_THREAD_VARS = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "NUMEXPR_MAX_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "RAYON_NUM_THREADS",
)
_BATCH_WORKER = "--_batch-worker" in sys.argv
if not _BATCH_WORKER:
    for _v in _THREAD_VARS:
        os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402

import nlwfs  # noqa: E402
import numpy as np  # noqa: E402
from nlwfs.cpu import cpu_summary  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


# ----------------------------------------------------------------------------- hcipy sensor


def filter_profiles(s: np.ndarray, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """T+ = sin(theta)/sqrt2, T- = cos(theta)/sqrt2, theta = pi/4((1+s)(1-beta) + 2 beta H(s)),
    zero outside |s| < 1 (Landman & Haffert 2020, with the project's normalisation)."""
    theta = 0.25 * np.pi * ((1.0 + s) * (1.0 - beta) + 2.0 * beta * np.heaviside(s, 0.5))
    inside = np.abs(s) < 1.0
    return (
        np.where(inside, np.sin(theta), 0.0) / np.sqrt(2.0),
        np.where(inside, np.cos(theta), 0.0) / np.sqrt(2.0),
    )


class HcipyODWFS:
    """The g-ODWFS from hcipy parts: 1 pupil->focal propagation, 4 filters, 4 focal->pupil."""

    def __init__(self, cfg, shift_focal: bool = False):
        import hcipy

        self.hcipy = hcipy
        d, wl = cfg.diameter_m, cfg.wavelength_m
        hw, q = cfg.filter_halfwidth_lod, cfg.focal_sampling
        self.wavelength = wl
        self.n, self.n_out = cfg.pupil_pixels, cfg.output_pixels
        self.pupil_grid = hcipy.make_pupil_grid(self.n, d)
        self.output_grid = hcipy.make_pupil_grid(self.n_out, d)
        self.aperture = hcipy.make_circular_aperture(d)(self.pupil_grid)
        self.valid = (
            np.asarray(hcipy.make_circular_aperture(d)(self.output_grid)).reshape(
                self.n_out, self.n_out
            )
            > 0
        )
        focal = hcipy.make_focal_grid(q=q, num_airy=hw, spatial_resolution=wl / d)
        if shift_focal:
            focal = focal.shifted(focal.delta / 2)
        self.focal_grid = focal
        self.to_focal = hcipy.FraunhoferPropagator(self.pupil_grid, focal, focal_length=1)
        # Used with .backward (exp(+i k u x / f)) -> upright output pupils.
        self.to_pupil = hcipy.FraunhoferPropagator(self.output_grid, focal, focal_length=1)
        lod = wl / d
        sx = focal.x / (hw * lod)
        sy = focal.y / (hw * lod)
        in_x, in_y = np.abs(sx) < 1, np.abs(sy) < 1
        tpx, tmx = filter_profiles(sx, cfg.beta)
        tpy, tmy = filter_profiles(sy, cfg.beta)
        self.filters = [
            hcipy.Field(tpx * in_y, focal),  # x+
            hcipy.Field(tmx * in_y, focal),  # x-
            hcipy.Field(tpy * in_x, focal),  # y+
            hcipy.Field(tmy * in_x, focal),  # y-
        ]

    def pupil_images(self, phase: np.ndarray, forward_rot180: bool = False) -> np.ndarray:
        hc = self.hcipy
        e0 = self.aperture * np.exp(
            1j * hc.Field(np.asarray(phase, float).ravel(), self.pupil_grid)
        )
        wf = hc.Wavefront(e0, self.wavelength)
        p0 = wf.total_power
        wf_f = self.to_focal.forward(wf)
        out = np.empty((4, self.n_out, self.n_out))
        if forward_rot180:
            fwd = hc.FraunhoferPropagator(self.focal_grid, self.output_grid, focal_length=1)
        for k, t in enumerate(self.filters):
            wf_k = hc.Wavefront(wf_f.electric_field * t, self.wavelength)
            if forward_rot180:
                img = np.asarray(fwd.forward(wf_k).power).reshape(self.n_out, self.n_out)[
                    ::-1, ::-1
                ]
            else:
                img = np.asarray(self.to_pupil.backward(wf_k).power).reshape(self.n_out, self.n_out)
            out[k] = img / p0
        return out

    def measure_phase(self, phase: np.ndarray) -> np.ndarray:
        img = self.pupil_images(phase)
        out = np.zeros((2, self.n_out, self.n_out), np.float64)
        for k in range(2):
            ip, im = img[2 * k], img[2 * k + 1]
            tot = ip + im
            ok = self.valid & (tot > 0)
            out[k][ok] = (ip[ok] - im[ok]) / tot[ok]
        return out


# ----------------------------------------------------------------------------- inputs


def dm_frames(sim, n_frames: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random DM shapes with pupil RMS log-spaced over 0.1-2 rad: (coeffs f32, phases f32, rms)."""
    mask = sim.pupil_mask
    targets = np.geomspace(0.1, 2.0, n_frames)
    coeffs, phases = [], []
    for t in targets:
        c = rng.normal(size=sim.num_actuators)
        ph = sim.dm_phase(c.astype(np.float32))
        c = (c * t / ph[mask].std()).astype(np.float32)
        coeffs.append(c)
        phases.append(sim.dm_phase(c).astype(np.float32))
    rms = np.array([p[mask].std() for p in phases])
    return np.stack(coeffs), np.stack(phases), rms


def turbulence_frames(cfg, n_frames: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Von Karman screens from hcipy's InfiniteAtmosphericLayer (r0, L0 of the config),
    piston removed and rescaled to 0.5-2 rad RMS (a corrected-residual-like range), plus
    one at full strength."""
    import hcipy

    grid = hcipy.make_pupil_grid(cfg.pupil_pixels, cfg.diameter_m)
    mask = (
        np.asarray(hcipy.make_circular_aperture(cfg.diameter_m)(grid)).reshape(
            cfg.pupil_pixels, cfg.pupil_pixels
        )
        > 0
    )
    cn2 = hcipy.Cn_squared_from_fried_parameter(cfg.r0_m, cfg.r0_wavelength_m)
    layer = hcipy.InfiniteAtmosphericLayer(
        grid, cn2, L0=cfg.outer_scale_m, velocity=cfg.wind_ms, seed=seed
    )
    targets = list(np.linspace(0.5, 2.0, max(n_frames - 1, 1))) + [None]
    phases, rms = [], []
    for t in targets[:n_frames]:
        layer.t += 0.5  # 2.5 m of wind shift between screens
        ph = np.asarray(layer.phase_for(cfg.wavelength_m)).reshape(cfg.pupil_pixels, -1)
        ph = ph - ph[mask].mean()
        if t is not None:
            ph = ph * (t / ph[mask].std())
        ph = ph.astype(np.float32)
        phases.append(ph)
        rms.append(float(ph[mask].std()))
    return np.stack(phases), np.array(rms)


# ----------------------------------------------------------------------------- helpers


def diff_stats(a: np.ndarray, b: np.ndarray, valid: np.ndarray) -> dict:
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64))[..., valid]
    return {"rms": float(np.sqrt(np.mean(d**2))), "max": float(np.abs(d).max())}


def median_time(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def batch_worker(beta: float, batch: int, repeats: int) -> None:
    """Runs in a subprocess with the default (all-core) thread pools; prints JSON."""
    cfg = nlwfs.Config.preset("paper", beta=beta)
    sim = nlwfs.Simulator(cfg)
    rng = np.random.default_rng(3)
    c = (0.05 * rng.normal(size=(batch, sim.num_actuators))).astype(np.float32)
    sim.measure_batch(c[: min(batch, 4)])  # warm-up (thread pool, plans)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sim.measure_batch(c)
        ts.append(time.perf_counter() - t0)
    t = float(np.median(ts))
    print(
        json.dumps(
            {
                "batch": batch,
                "threads": int(nlwfs._native.num_threads()),
                "s_per_batch": t,
                "ms_per_frame": 1e3 * t / batch,
                "frames_per_s": batch / t,
            }
        )
    )


# ----------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--beta", type=float, default=1.0 / 3.0)
    ap.add_argument("--frames", type=int, default=20, help="random DM shapes (0.1-2 rad RMS)")
    ap.add_argument("--turbulence", type=int, default=6, help="von Karman screens")
    ap.add_argument("--repeats", type=int, default=50, help="timing repeats per implementation")
    ap.add_argument("--batch", type=int, default=64, help="batch size for measure_batch")
    ap.add_argument("--no-reference", action="store_true", help="skip the numpy reference")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--_batch-worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args._batch_worker:
        batch_worker(args.beta, args.batch, max(3, args.repeats // 4))
        return

    import hcipy

    t_start = time.perf_counter()
    cfg = nlwfs.Config.preset("paper", beta=args.beta)
    sim = nlwfs.Simulator(cfg)
    hc = HcipyODWFS(cfg, shift_focal=False)
    valid = sim.valid_mask
    assert np.array_equal(valid, hc.valid), "valid masks differ"
    assert np.array_equal(sim.pupil_mask, np.asarray(hc.aperture).reshape(sim.pupil_mask.shape) > 0)
    rng = np.random.default_rng(2020)

    coeffs, dm_ph, dm_rms = dm_frames(sim, args.frames, rng)
    turb_ph, turb_rms = (
        turbulence_frames(cfg, args.turbulence, seed=11)
        if args.turbulence
        else (
            np.zeros((0,) + sim.pupil_mask.shape, np.float32),
            np.zeros(0),
        )
    )

    # -- accuracy -----------------------------------------------------------------------------
    nl_dm = np.stack([sim.measure_phase(p) for p in dm_ph])
    nl_dm_c = np.stack([sim.measure(c) for c in coeffs])
    hc_dm = np.stack([hc.measure_phase(p) for p in dm_ph])
    nl_tb = np.stack([sim.measure_phase(p) for p in turb_ph]) if len(turb_ph) else None
    hc_tb = np.stack([hc.measure_phase(p) for p in turb_ph]) if len(turb_ph) else None

    rows = []
    rows.append(("DM, measure_phase vs hcipy", diff_stats(nl_dm, hc_dm, valid), len(dm_ph)))
    rows.append(("DM, measure(coeffs) vs hcipy", diff_stats(nl_dm_c, hc_dm, valid), len(dm_ph)))
    per_frame_dm = [diff_stats(nl_dm[i], hc_dm[i], valid)["rms"] for i in range(len(dm_ph))]
    if nl_tb is not None:
        rows.append(
            ("von Karman, measure_phase vs hcipy", diff_stats(nl_tb, hc_tb, valid), len(turb_ph))
        )
        per_frame_tb = [diff_stats(nl_tb[i], hc_tb[i], valid)["rms"] for i in range(len(turb_ph))]
    else:
        per_frame_tb = []

    # Image-level comparison on one frame (fractions of light).
    im_nl = sim.pupil_images(dm_ph[-1])
    im_hc = hc.pupil_images(dm_ph[-1])
    image_rel = float(np.abs(im_nl - im_hc).max() / im_hc.max())
    flat = np.zeros(sim.pupil_mask.shape, np.float32)
    flat_sum = {
        "nlwfs": float(sim.pupil_images(flat).sum()),
        "hcipy": float(hc.pupil_images(flat).sum()),
    }

    # Orientation: forward focal->pupil + rot180 == backward.
    rot_check = float(
        np.abs(hc.pupil_images(dm_ph[-1], forward_rot180=True) - im_hc).max() / im_hc.max()
    )

    # Convention check: hcipy's default (origin-centred) focal grid.
    hc0 = HcipyODWFS(cfg, shift_focal=True)
    k0 = min(5, len(dm_ph))
    hc0_dm = np.stack([hc0.measure_phase(p) for p in dm_ph[-k0:]])
    rows.append(
        (
            "DM, hcipy half-pixel-shifted focal grid vs default",
            diff_stats(hc0_dm, hc_dm[-k0:], valid),
            k0,
        )
    )

    # Third opinion: the plain-numpy reference of the tests.
    if not args.no_reference:
        sys.path.insert(0, os.path.join(HERE, "..", "tests"))
        import reference_odwfs as ref

        r = ref.ReferenceODWFS(ref.params_from_config(cfg))
        ref_dm = np.stack([r.measure_phase(p.astype(np.float64)) for p in dm_ph])
        rows.append(("DM, numpy reference vs hcipy", diff_stats(ref_dm, hc_dm, valid), len(dm_ph)))
        rows.append(
            ("DM, measure_phase vs numpy reference", diff_stats(nl_dm, ref_dm, valid), len(dm_ph))
        )

    # -- timing (one core) ----------------------------------------------------------------------
    ph0 = dm_ph[len(dm_ph) // 2]
    c0 = coeffs[len(coeffs) // 2]
    t_hc = median_time(lambda: hc.measure_phase(ph0), args.repeats)
    t_nl = median_time(lambda: sim.measure_phase(ph0), args.repeats * 5)
    t_nl_c = median_time(lambda: sim.measure(c0), args.repeats * 5)
    t_nl_noise = median_time(lambda: sim.measure_phase(ph0, photons=1e6, seed=1), args.repeats * 5)
    threads_single = int(nlwfs._native.num_threads())

    # -- batch throughput (all cores, fresh process) ------------------------------------------
    env = {k: v for k, v in os.environ.items() if k not in _THREAD_VARS}
    proc = subprocess.run(
        [
            sys.executable,
            os.path.abspath(__file__),
            "--_batch-worker",
            "--beta",
            repr(args.beta),
            "--batch",
            str(args.batch),
            "--repeats",
            str(args.repeats),
        ],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    batch = json.loads(proc.stdout.strip().splitlines()[-1])

    # -- report ---------------------------------------------------------------------------------
    cpu = nlwfs.cpu_features()
    print(
        f"g-ODWFS: nlwfs {nlwfs.__version__} vs hcipy {hcipy.__version__} (numpy {np.__version__})"
    )
    print(
        f"paper sensor: N={cfg.pupil_pixels}, n_out={cfg.output_pixels}, "
        f"hw={cfg.filter_halfwidth_lod:g}, q={cfg.focal_sampling:g}, beta={cfg.beta:.4g}, "
        f"{sim.num_actuators} actuators; {os.cpu_count()} cpus, {cpu_summary()}"
    )
    turb_txt = ", ".join(f"{x:.2f}" for x in turb_rms) if len(turb_rms) else "-"
    print(
        f"inputs: {len(dm_ph)} DM shapes, RMS {dm_rms.min():.2f}-{dm_rms.max():.2f} rad; "
        f"{len(turb_ph)} von Karman screens, RMS {turb_txt} rad"
    )
    print()
    w = 48
    head = "normalised differences (valid pixels, x and y)"
    print(f"{head:<{w}} {'frames':>6} {'RMS diff':>10} {'max diff':>10}")
    for name, st, nf in rows:
        print(f"{name:<{w}} {nf:>6d} {st['rms']:>10.2e} {st['max']:>10.2e}")
    print(f"{'pupil images, max |diff| / peak (one frame)':<{w}} {1:>6d} {image_rel:>10.2e}")
    print(f"{'hcipy forward+rot180 vs backward, / peak':<{w}} {1:>6d} {rot_check:>10.2e}")
    print(
        f"flat wavefront, sum of the 4 images: nlwfs {flat_sum['nlwfs']:.6f}, "
        f"hcipy {flat_sum['hcipy']:.6f}"
    )
    print()
    t_batch = 1e-3 * batch["ms_per_frame"]
    timing_rows = [
        ("hcipy, 1 thread", t_hc),
        (f"nlwfs measure_phase, 1 thread (rayon {threads_single})", t_nl),
        ("nlwfs measure(coeffs), 1 thread", t_nl_c),
        ("nlwfs measure_phase + photon noise, 1 thread", t_nl_noise),
        (f"nlwfs measure_batch({batch['batch']}), {batch['threads']} threads", t_batch),
    ]
    t_head = f"time per frame (median), nlwfs tier {cpu['tier']}"
    print(f"{t_head:<{w}} {'ms':>10} {'speed-up':>10}")
    for name, t in timing_rows:
        print(f"{name:<{w}} {1e3 * t:>10.3f} {t_hc / t:>10.1f}")
    print(f"{'':<{w}} ({batch['frames_per_s']:.0f} frames/s in the batch)")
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
                "cpus": os.cpu_count(),
                "platform": platform.platform(),
                "processor": platform.processor(),
                "cpu_features": cpu,
                "kernel_tier": cpu["tier"],
            },
            "config": json.loads(cfg.core_json()),
            "frames": {
                "dm": len(dm_ph),
                "dm_rms_rad": dm_rms.tolist(),
                "turbulence_rms_rad": turb_rms.tolist(),
            },
            "accuracy": {name: {**st, "frames": nf} for name, st, nf in rows},
            "per_frame_rms_dm": per_frame_dm,
            "per_frame_rms_turbulence": per_frame_tb,
            "image_max_rel_diff": image_rel,
            "hcipy_forward_rot180_vs_backward": rot_check,
            "flat_image_sum": flat_sum,
            "hcipy_orientation": "FraunhoferPropagator(output_grid, focal_grid).backward (upright)",
            "hcipy_focal_grid": "make_focal_grid(q, num_airy) (default, origin-centred)",
            "timing_ms": {
                "hcipy_1thread": 1e3 * t_hc,
                "nlwfs_measure_phase_1thread": 1e3 * t_nl,
                "nlwfs_measure_coeffs_1thread": 1e3 * t_nl_c,
                "nlwfs_measure_phase_noise_1thread": 1e3 * t_nl_noise,
                "nlwfs_batch_per_frame": batch["ms_per_frame"],
            },
            "speedup_1thread": t_hc / t_nl,
            "batch": batch,
        }
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
