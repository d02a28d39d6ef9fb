"""The fitting-error test of a reconstructor: its DM-space response to turbulence the DM cannot fit.

Every closed-loop residual carries the DM's fitting error: the part of the turbulence beyond the
DM's reach (spatial frequencies above ``actuators_across / (2 D)``, and whatever of the rest the
influence functions cannot reproduce). The best DM command for such a wavefront is **zero**, so a
reconstructor's response to it is pure error that the loop integrates. A linear MVM answers it
with little (aliasing only); a CNN trained on DM shapes alone may read it as a large aberration
and wreck the loop (``../shared/notes/paper-scale-study.md``: 1.5 rad RMS at r0 = 20 cm, against
0.02 rad for the MVM, at 848 actuators).

:func:`fitting_error_response` measures it: for each Fried parameter, ``screens`` pure
fitting-error screens (:func:`nlwfs.dataset.highorder_phase` with ``fraction = 1``) are sensed
with a flat DM (with the configured photon noise), each reconstructor returns coefficients
``c_hat``, and the figure of merit is the DM phase RMS of ``c_hat`` over the pupil (piston
removed, rad at the sensing wavelength). A row with ``r0_m = inf`` senses a flat wavefront with
the same noise: the noise-only response each number should be compared with.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ._args import integer
from .config import Config

__all__ = ["DEFAULT_R0_M", "fitting_error_response"]

#: Fried parameters (m, at ``config.r0_wavelength_m``) of the test: the paper's 20 and 10 cm and
#: a good-seeing 40 cm.
DEFAULT_R0_M: tuple[float, ...] = (0.40, 0.20, 0.10)


def fitting_error_response(
    config: Config,
    reconstructors: Mapping[str, Any],
    r0_m: Sequence[float] = DEFAULT_R0_M,
    screens: int = 16,
    seed: int = 0,
    photons: float | str | None = "config",
    noise_floor: bool = True,
) -> list[dict[str, Any]]:
    """The DM-space response of each reconstructor (label -> object with ``reconstruct_batch``
    of ``(B, 2, m, m)`` frames returning ``(B, n_act)`` coefficients) to pure fitting error.

    For each ``r0`` in ``r0_m`` (m, at ``config.r0_wavelength_m``), ``screens`` screens from
    ``highorder_phase(config, indices, seed, {"fraction": 1, "r0_range_m": [r0, r0]})`` (the
    ``k``-th r0 uses sample indices ``k * screens ...``, so each r0 gets its own screens and the
    same seed gives the same screens), sensed with zero DM command at ``photons`` (``"config"``:
    the config's flux; ``None``: noiseless) from noise stream ``seed``.

    Returns one row per (r0, reconstructor): ``r0_m``, ``reconstructor``, ``screens``,
    ``fitting_phase_rms_rad`` (mean phase RMS of the screens over the pupil),
    ``response_rms_rad`` (mean DM phase RMS of ``c_hat``, piston removed; the right answer is
    0), ``response_std_rad``, ``response_max_rad``. With ``noise_floor`` a first row per
    reconstructor has ``r0_m = inf``: a flat wavefront, the noise-only response."""
    from .dataset import highorder_phase
    from .simulator import Simulator

    screens = integer("screens", screens, 1, 100_000)
    seed = integer("seed", seed, 0, 2**64 - 1)
    r0s = [float(r) for r in r0_m]
    if not r0s or not all(math.isfinite(r) and r > 0 for r in r0s):
        raise ValueError(f"`r0_m` must be positive finite Fried parameters, got {list(r0_m)}")
    if not reconstructors:
        raise ValueError("`reconstructors` is empty")
    sim = Simulator(config)
    mask = sim.pupil_mask
    n = config.pupil_pixels
    ph = config.photons if photons == "config" else photons
    zeros = np.zeros((screens, sim.num_actuators), np.float32)

    def dm_rms(c: np.ndarray) -> float:
        p = sim.dm_phase(c)[mask]
        return float(np.sqrt(np.mean((p - p.mean()) ** 2)))

    levels: list[tuple[float, np.ndarray | None]] = []
    if noise_floor:
        levels.append((math.inf, None))
    for k, r0 in enumerate(r0s):
        idx = np.arange(k * screens, (k + 1) * screens)
        _, phase = highorder_phase(config, idx, seed, {"fraction": 1.0, "r0_range_m": [r0, r0]})
        levels.append((r0, phase))
    rows: list[dict[str, Any]] = []
    for k, (r0, phase) in enumerate(levels):
        extra = np.zeros((screens, n, n), np.float32) if phase is None else phase
        fit = 0.0 if phase is None else float(np.mean([_rms(p[mask]) for p in phase]))
        # Noise streams: level k uses indices k * screens ... (disjoint across levels).
        meas = sim.measure_batch(
            zeros, photons=ph, seed=seed, first_index=k * screens, extra_phase=extra
        )
        for label, rec in reconstructors.items():
            c_hat = np.asarray(rec.reconstruct_batch(meas), dtype=np.float32)
            if c_hat.shape != zeros.shape:
                raise ValueError(
                    f"reconstructor {label!r} returned shape {c_hat.shape}, expected {zeros.shape}"
                )
            resp = np.array([dm_rms(c) for c in c_hat])
            rows.append(
                {
                    "r0_m": r0,
                    "reconstructor": str(label),
                    "screens": screens,
                    "fitting_phase_rms_rad": fit,
                    "response_rms_rad": float(resp.mean()),
                    "response_std_rad": float(resp.std(ddof=1)) if screens > 1 else 0.0,
                    "response_max_rad": float(resp.max()),
                }
            )
    return rows


def _rms(v: np.ndarray) -> float:
    v = np.asarray(v, np.float64)
    return float(np.sqrt(np.mean((v - v.mean()) ** 2)))
