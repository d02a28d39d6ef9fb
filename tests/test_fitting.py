"""The fitting-error test (``nlwfs.fitting``): a reconstructor's response to turbulence the DM
cannot fit, whose right answer is a zero command."""

from __future__ import annotations

import math

import nlwfs
import numpy as np
import pytest
from nlwfs.fitting import fitting_error_response

TINY = dict(pupil_pixels=64, output_pixels=16, actuators_across=8, filter_halfwidth_lod=20.0)


@pytest.fixture(scope="module")
def cfg() -> nlwfs.Config:
    return nlwfs.Config.preset("quick", beta=1 / 3, **TINY)


@pytest.fixture(scope="module")
def mvm(cfg: nlwfs.Config) -> nlwfs.Mvm:
    return nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=0, n_val=64)


class Fixed:
    """A stand-in reconstructor that answers every frame with one command."""

    def __init__(self, c: np.ndarray) -> None:
        self.c = c.astype(np.float32)

    def reconstruct_batch(self, frames: np.ndarray) -> np.ndarray:
        return np.repeat(self.c[None], len(frames), axis=0)


class Amplified:
    """A fake model that answers ``gain`` times what the MVM answers: it reads fitting error as
    signal ``gain`` times more strongly."""

    def __init__(self, mvm: nlwfs.Mvm, gain: float) -> None:
        self.mvm, self.gain = mvm, gain

    def reconstruct_batch(self, frames: np.ndarray) -> np.ndarray:
        return self.gain * np.asarray(self.mvm.reconstruct_batch(frames))


def test_response_grows_with_the_fitting_error_and_stays_small_for_the_mvm(cfg, mvm) -> None:
    rows = fitting_error_response(cfg, {"MVM": mvm}, r0_m=(0.4, 0.2, 0.1), screens=8, seed=3)
    assert [r["r0_m"] for r in rows] == [math.inf, 0.4, 0.2, 0.1]
    fit = [r["fitting_phase_rms_rad"] for r in rows]
    resp = [r["response_rms_rad"] for r in rows]
    assert fit[0] == 0.0
    # Kolmogorov: the fitting error scales as r0^(-5/6); 0.4 -> 0.1 m is 4^(5/6) = 3.17x.
    assert fit[1] < fit[2] < fit[3]
    assert fit[3] / fit[1] == pytest.approx(4 ** (5 / 6), rel=0.25)
    # The MVM answers unfittable turbulence with much less than its own size (aliasing only)...
    for f, r in zip(fit[1:], resp[1:], strict=True):
        assert r < 0.5 * f
    # ... but more than with a flat wavefront (noise only), and more at smaller r0.
    assert resp[0] < resp[3]
    assert resp[1] < resp[3]


def test_zero_and_fixed_commands_are_measured_exactly(cfg) -> None:
    sim = nlwfs.Simulator(cfg)
    c = np.random.default_rng(1).normal(0.0, 0.2, sim.num_actuators)
    p = sim.dm_phase(c)[sim.pupil_mask]
    expect = float(np.sqrt(np.mean((p - p.mean()) ** 2)))
    rows = fitting_error_response(
        cfg,
        {"zero": Fixed(np.zeros(sim.num_actuators)), "fixed": Fixed(c)},
        r0_m=(0.2,),
        screens=3,
        seed=0,
        noise_floor=False,
    )
    by = {r["reconstructor"]: r for r in rows}
    assert by["zero"]["response_rms_rad"] == 0.0
    assert by["fixed"]["response_rms_rad"] == pytest.approx(expect, rel=1e-5)
    assert by["fixed"]["response_std_rad"] == pytest.approx(0.0, abs=1e-6)


def test_a_model_that_reads_fitting_error_as_signal_is_caught(cfg, mvm) -> None:
    from nlwfs.report import check_fitting

    rows = fitting_error_response(
        cfg, {"MVM": mvm, "CNN+MVM": Amplified(mvm, 3.0)}, r0_m=(0.2, 0.1), screens=4, seed=1
    )
    for r in rows:
        r["beta"], r["r0_cm"] = "1/3", r.pop("r0_m") * 100
    check = check_fitting(rows)
    assert not check["pass"] and check["worst_ratio"] == pytest.approx(3.0, rel=1e-4)
    mvm_rows = [r for r in rows if r["reconstructor"] == "MVM"]
    mild = [
        {**r, "reconstructor": "CNN+MVM", "response_rms_rad": 1.5 * r["response_rms_rad"]}
        for r in mvm_rows
    ]
    check = check_fitting(mvm_rows + mild)
    assert check["pass"] and check["worst_ratio"] == pytest.approx(1.5)
    assert len(check["rows"]) == 2  # the flat (noise-only) row is not judged


def test_same_seed_same_numbers_and_bad_input(cfg, mvm) -> None:
    a = fitting_error_response(cfg, {"MVM": mvm}, r0_m=(0.2,), screens=2, seed=5)
    b = fitting_error_response(cfg, {"MVM": mvm}, r0_m=(0.2,), screens=2, seed=5)
    c = fitting_error_response(cfg, {"MVM": mvm}, r0_m=(0.2,), screens=2, seed=6)
    assert a == b and a != c
    with pytest.raises(ValueError, match="r0_m"):
        fitting_error_response(cfg, {"MVM": mvm}, r0_m=(0.0,))
    with pytest.raises(ValueError, match="screens"):
        fitting_error_response(cfg, {"MVM": mvm}, screens=0)
    with pytest.raises(ValueError, match="empty"):
        fitting_error_response(cfg, {})
    with pytest.raises(ValueError, match="shape"):
        fitting_error_response(cfg, {"bad": Fixed(np.zeros(3))}, r0_m=(0.2,), screens=2)
