"""nlwfs against the independent numpy reference in ``reference_odwfs.py``.

Small grids so that the whole file runs in seconds; the physics (filters, MFT
sampling, orientation, photometry, DM) is the same as at the paper's size.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import reference_odwfs as ref  # noqa: E402

nlwfs = pytest.importorskip("nlwfs")

BETAS = [0.0, 1.0 / 3.0, 1.0]

# (name, overrides of the "paper" preset)
GRIDS = {
    "small": dict(pupil_pixels=64, output_pixels=16, filter_halfwidth_lod=16.0, actuators_across=8),
    "hw50": dict(
        pupil_pixels=128, output_pixels=32, filter_halfwidth_lod=50.0, actuators_across=16
    ),
}

IMAGE_RTOL = 1e-5  # of the image peak
DIFF_ATOL = 1e-4
DM_ATOL = 1e-6


def _pair(grid: str, beta: float):
    cfg = nlwfs.Config.preset("paper", beta=beta, **GRIDS[grid])
    return cfg, nlwfs.Simulator(cfg), ref.ReferenceODWFS(ref.params_from_config(cfg))


_CACHE: dict = {}


def pair(grid: str, beta: float):
    key = (grid, beta)
    if key not in _CACHE:
        _CACHE[key] = _pair(grid, beta)
    return _CACHE[key]


def random_screen(n: int, mask: np.ndarray, rms: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth random phase (power-law spectrum ~ f^-11/3, low frequencies), piston
    removed and scaled to ``rms`` rad over ``mask``. Returned as float32-exact values."""
    f = np.fft.fftfreq(n)
    fy, fx = np.meshgrid(f, f, indexing="ij")
    fr = np.hypot(fx, fy)
    fr[0, 0] = np.inf
    amp = fr ** (-11.0 / 6.0)
    noise = rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))
    ph = np.real(np.fft.ifft2(noise * amp))
    ph -= ph[mask].mean()
    ph *= rms / ph[mask].std()
    return ph.astype(np.float32).astype(np.float64)


def random_dm(sim, rng: np.random.Generator, rms: float) -> np.ndarray:
    c = rng.normal(size=sim.num_actuators)
    return (c * rms / np.sqrt(np.mean(c**2))).astype(np.float32)


def phases(grid: str, beta: float):
    """A few screens of 0.5-2 rad RMS and a DM shape, same for every beta."""
    cfg, sim, r = pair(grid, beta)
    rng = np.random.default_rng(1234 + len(grid))
    out = [("flat", np.zeros((cfg.pupil_pixels,) * 2))]
    for rms in (0.5, 1.0, 2.0):
        out.append((f"screen{rms}", random_screen(cfg.pupil_pixels, r.pupil_mask, rms, rng)))
    c = random_dm(sim, rng, 1.0)
    out.append(("dm", r.dm_phase(c.astype(np.float64)).astype(np.float32).astype(np.float64)))
    return out


# --------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("grid", list(GRIDS))
def test_masks_and_actuators(grid):
    cfg, sim, r = pair(grid, 1.0 / 3.0)
    np.testing.assert_array_equal(sim.pupil_mask, r.pupil_mask)
    np.testing.assert_array_equal(sim.valid_mask, r.valid_mask)
    pos = r.actuator_positions
    assert sim.num_actuators == len(pos)
    assert sim.num_measurements == 2 * int(r.valid_mask.sum())
    np.testing.assert_allclose(np.asarray(sim.actuator_positions), pos, atol=1e-9)


def test_paper_counts():
    """Counts quoted in the spec / paper (reference side only; nlwfs side is cheap)."""
    assert ref.circular_mask(256, 8.0).sum() == 51468
    assert ref.circular_mask(64, 8.0).sum() == 3228
    assert len(ref.actuator_positions(32, 8.0)) == 848
    assert len(ref.actuator_positions(16, 8.0)) == 216
    sim = nlwfs.Simulator(nlwfs.Config.preset("paper"))
    assert sim.num_actuators == 848
    assert int(sim.pupil_mask.sum()) == 51468
    assert int(sim.valid_mask.sum()) == 3228


@pytest.mark.parametrize("grid", list(GRIDS))
def test_dm_phase(grid):
    cfg, sim, r = pair(grid, 1.0 / 3.0)
    rng = np.random.default_rng(7)
    for _ in range(3):
        c = random_dm(sim, rng, 1.0)
        got = sim.dm_phase(c)
        want = r.dm_phase(c.astype(np.float64))
        assert got.shape == want.shape
        scale = max(1.0, np.abs(want).max())
        err = np.abs(got - want).max()
        assert err <= DM_ATOL * scale, f"dm_phase max error {err:.3g} (peak {scale:.3g})"
    # A single poked actuator: peak 1 - exp(-rc^2 / 2 sigma^2) at its centre, zero beyond rc.
    c = np.zeros(sim.num_actuators, np.float32)
    c[sim.num_actuators // 2] = 1.0
    np.testing.assert_allclose(sim.dm_phase(c), r.dm_phase(c.astype(float)), atol=DM_ATOL)


# --------------------------------------------------------------------------- optics


@pytest.mark.parametrize("beta", BETAS, ids=["b0", "b1_3", "b1"])
@pytest.mark.parametrize("grid", list(GRIDS))
def test_pupil_images_and_differences(grid, beta):
    cfg, sim, r = pair(grid, beta)
    for name, ph in phases(grid, beta):
        want = r.pupil_images(ph)
        got = np.asarray(sim.pupil_images(ph.astype(np.float32)))
        assert got.shape == want.shape == (4, cfg.output_pixels, cfg.output_pixels)
        peak = want.max()
        err = np.abs(got - want).max()
        assert err <= IMAGE_RTOL * peak, (
            f"{grid} beta={beta:.3g} {name}: images differ by {err:.3g} = {err / peak:.3g} of peak"
        )

        want_d = r.normalised_differences(want)
        got_d = np.asarray(sim.measure_phase(ph.astype(np.float32)))
        assert got_d.dtype == np.float32
        assert got_d.shape == (2, cfg.output_pixels, cfg.output_pixels)
        assert np.all(got_d[:, ~r.valid_mask] == 0)
        err_d = np.abs(got_d - want_d).max()
        assert err_d <= DIFF_ATOL, f"{grid} beta={beta:.3g} {name}: differences off by {err_d:.3g}"


@pytest.mark.parametrize("grid", list(GRIDS))
def test_flat_photometry(grid):
    """Flat wavefront: the four images hold ~97 % of the light (filter power 1/2 per arm,
    minus what falls outside the focal square and the output pupil)."""
    cfg, sim, r = pair(grid, 1.0 / 3.0)
    ph = np.zeros((cfg.pupil_pixels,) * 2)
    want = r.pupil_images(ph)
    got = np.asarray(sim.pupil_images(ph.astype(np.float32)))
    np.testing.assert_allclose(got.sum(), want.sum(), rtol=1e-5)
    np.testing.assert_allclose(got.sum(axis=(1, 2)), want.sum(axis=(1, 2)), rtol=1e-5)


@pytest.mark.parametrize("beta", BETAS, ids=["b0", "b1_3", "b1"])
def test_measure_batch_matches_reference(beta):
    """The DM path end to end (coefficients -> differences), several frames at once."""
    cfg, sim, r = pair("small", beta)
    rng = np.random.default_rng(99)
    coeffs = np.stack([random_dm(sim, rng, rms) for rms in (0.3, 1.0, 2.0)])
    got = np.asarray(sim.measure_batch(coeffs))
    for k, c in enumerate(coeffs):
        want = r.measure(c.astype(np.float64))
        err = np.abs(got[k] - want).max()
        assert err <= DIFF_ATOL, f"beta={beta:.3g} frame {k}: differences off by {err:.3g}"
        np.testing.assert_array_equal(got[k], np.asarray(sim.measure(c)))


def test_tilt_orientation():
    """A +x tilt moves the focal spot to +u; with upright images the x difference is
    uniform in sign and the y difference ~0 (guards against flips/transposes)."""
    cfg, sim, r = pair("small", 0.0)
    x = ref.pixel_centres(cfg.pupil_pixels, cfg.diameter_m)
    xx = np.broadcast_to(x[None, :], (cfg.pupil_pixels,) * 2)
    ph = (2 * np.pi * 2.0 * xx / cfg.diameter_m).astype(np.float32)  # 2 lambda/D tilt along +x
    want = r.measure_phase(ph.astype(np.float64))
    got = np.asarray(sim.measure_phase(ph))
    v = r.valid_mask
    assert want[0][v].mean() > 0.05 and abs(want[1][v].mean()) < 1e-6
    assert np.abs(got - want).max() <= DIFF_ATOL
