"""Plain-numpy reference model of the generalised Optical Differentiation WFS.

Written from the written specification only (Landman & Haffert 2020, with the
project's binding conventions), independently of the Rust core, so that the two
can be checked against each other.  Slow but explicit: every propagation is a
matrix Fourier transform (MFT) in complex128.

Conventions
-----------
* Arrays are indexed ``[row = y, col = x]``.  Pixel centres of an ``n``-pixel
  grid across ``D`` are ``x_i = -D/2 + (i + 0.5) D / n``.
* Aperture: pupil pixel centres with ``r <= D/2``; the field is
  ``E0 = A exp(i phi)`` with ``A = 1`` inside.
* Focal plane: ``M = 2 hw q`` pixels at ``u_j = (j - (M-1)/2) / q`` (lambda/D);
  ``E_f(u, v) = sum E0 exp(-2 pi i (u x + v y) / D)``.
* Filters with ``s = u / hw`` (x) or ``s = v / hw`` (y), zero outside the unit
  square:  ``T+ = sin[pi/4 ((1+s)(1-beta) + 2 beta H(s))] / sqrt(2)``,
  ``T- = cos[...] / sqrt(2)``, ``H(0) = 1/2``.
* Back to an ``n_out`` pupil with ``exp(+2 pi i (u x' + v y') / D)`` (upright
  images).  Images are fractions of the input light per output pixel.
* Measurement: ``(I+ - I-) / (I+ + I-)`` for x and y, zero outside the valid
  output pixels (centres with ``r <= D/2``) and where ``I+ + I- = 0``.

Only numpy is needed.  Every function takes its parameters explicitly; the
``*_from_config`` helpers read them from anything with the ``nlwfs.Config``
attribute names (an ``nlwfs.Config``, a dict, or a namespace).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "Params",
    "params_from_config",
    "pixel_centres",
    "circular_mask",
    "actuator_positions",
    "influence_matrix",
    "dm_phase",
    "focal_coordinates",
    "filter_profiles",
    "mft_matrix",
    "pupil_images",
    "normalised_differences",
    "measure_phase",
    "ReferenceODWFS",
]


# --------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Params:
    """Optical parameters of the sensor (names follow ``nlwfs.Config``)."""

    diameter_m: float = 8.0
    pupil_pixels: int = 256
    output_pixels: int = 64
    beta: float = 1.0 / 3.0
    filter_halfwidth_lod: float = 50.0
    focal_sampling: float = 2.0
    actuators_across: int = 32
    influence_sigma_pitch: float = 1.0
    influence_cutoff_pitch: float = 3.0
    wavelength_m: float = 1e-6  # irrelevant once phases are in radians


def params_from_config(config: Any) -> Params:
    """Build :class:`Params` from an ``nlwfs.Config``, a mapping or a namespace."""
    names = Params.__dataclass_fields__.keys()
    values = {}
    for name in names:
        if isinstance(config, Mapping):
            if name in config:
                values[name] = config[name]
        elif hasattr(config, name):
            values[name] = getattr(config, name)
    p = Params(**values)
    return Params(
        diameter_m=float(p.diameter_m),
        pupil_pixels=int(p.pupil_pixels),
        output_pixels=int(p.output_pixels),
        beta=float(p.beta),
        filter_halfwidth_lod=float(p.filter_halfwidth_lod),
        focal_sampling=float(p.focal_sampling),
        actuators_across=int(p.actuators_across),
        influence_sigma_pitch=float(p.influence_sigma_pitch),
        influence_cutoff_pitch=float(p.influence_cutoff_pitch),
        wavelength_m=float(p.wavelength_m),
    )


# --------------------------------------------------------------------------
# Grids and apertures
# --------------------------------------------------------------------------


def pixel_centres(n: int, diameter: float) -> np.ndarray:
    """Pixel centres ``-D/2 + (i + 0.5) D / n`` (m), ``i = 0..n-1``."""
    i = np.arange(n, dtype=np.float64)
    return -0.5 * diameter + (i + 0.5) * (diameter / n)


def circular_mask(n: int, diameter: float) -> np.ndarray:
    """``(n, n)`` bool: pixel centres with ``r <= D/2``."""
    c = pixel_centres(n, diameter)
    yy, xx = np.meshgrid(c, c, indexing="ij")
    # Compare in units of the pixel pitch to avoid rounding at the rim.
    pitch = diameter / n
    r2 = (xx / pitch) ** 2 + (yy / pitch) ** 2
    return r2 <= (0.5 * n) ** 2 * (1.0 + 1e-12)


# --------------------------------------------------------------------------
# Deformable mirror
# --------------------------------------------------------------------------


def actuator_positions(actuators_across: int, diameter: float) -> np.ndarray:
    """``(n_act, 2)`` actuator centres ``(x, y)`` in m, row-major (y outer).

    Actuators on a square grid of pitch ``D / n``; kept when their centre lies
    within ``D/2 + pitch/2`` of the optical axis.
    """
    pitch = diameter / actuators_across
    c = pixel_centres(actuators_across, diameter)
    keep_r = 0.5 * diameter + 0.5 * pitch
    pos = []
    for y in c:  # y outer
        for x in c:  # x inner
            if np.hypot(x, y) <= keep_r * (1.0 + 1e-12):
                pos.append((x, y))
    return np.asarray(pos, dtype=np.float64).reshape(-1, 2)


def influence_matrix(
    pupil_pixels: int,
    diameter: float,
    actuators_across: int,
    sigma_pitch: float = 1.0,
    cutoff_pitch: float = 3.0,
) -> np.ndarray:
    """``(n_act, N*N)`` influence functions on the full pupil grid.

    ``f(r) = exp(-r^2 / (2 sigma^2)) - exp(-rc^2 / (2 sigma^2))`` for
    ``r < rc`` and 0 beyond.
    """
    pitch = diameter / actuators_across
    sigma = sigma_pitch * pitch
    rc = cutoff_pitch * pitch
    c = pixel_centres(pupil_pixels, diameter)
    yy, xx = np.meshgrid(c, c, indexing="ij")
    pos = actuator_positions(actuators_across, diameter)
    out = np.zeros((len(pos), pupil_pixels * pupil_pixels), dtype=np.float64)
    floor = np.exp(-(rc**2) / (2.0 * sigma**2))
    for k, (ax, ay) in enumerate(pos):
        r2 = (xx - ax) ** 2 + (yy - ay) ** 2
        f = np.exp(-r2 / (2.0 * sigma**2)) - floor
        f[r2 >= rc**2] = 0.0
        out[k] = f.ravel()
    return out


def dm_phase(
    coeffs: np.ndarray,
    pupil_pixels: int,
    diameter: float,
    actuators_across: int,
    sigma_pitch: float = 1.0,
    cutoff_pitch: float = 3.0,
) -> np.ndarray:
    """DM phase ``sum_i c_i f_i`` (rad) on the full ``(N, N)`` pupil grid."""
    m = influence_matrix(pupil_pixels, diameter, actuators_across, sigma_pitch, cutoff_pitch)
    c = np.asarray(coeffs, dtype=np.float64).reshape(-1)
    if c.shape[0] != m.shape[0]:
        raise ValueError(f"expected {m.shape[0]} coefficients, got {c.shape[0]}")
    return (c @ m).reshape(pupil_pixels, pupil_pixels)


# --------------------------------------------------------------------------
# Focal plane and filters
# --------------------------------------------------------------------------


def focal_pixels(halfwidth_lod: float, sampling: float) -> int:
    """Samples across the filter on hcipy's focal grid (one on the axis, u = k / q), keeping
    those strictly inside |u| < hw: ``M = 2 K + 1`` with ``K = ceil(hw q) - 1`` (199 at hw = 50,
    q = 2; hcipy's extra sample at u = -hw has zero transmission)."""
    hq = halfwidth_lod * sampling
    if not hq > 1:
        raise ValueError(f"hw q = {hq} must be > 1")
    k = int(np.ceil(hq - 1e-9 * hq)) - 1
    return 2 * k + 1


def focal_coordinates(halfwidth_lod: float, sampling: float) -> np.ndarray:
    """Focal pixel centres ``u_j = (j - (M-1)/2) / q`` in lambda/D (M odd: one at u = 0)."""
    m = focal_pixels(halfwidth_lod, sampling)
    j = np.arange(m, dtype=np.float64)
    return (j - 0.5 * (m - 1)) / sampling


def filter_profiles(s: np.ndarray, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Amplitude filters ``(T+, T-)`` at normalised coordinates ``s``.

    ``T+ = sin(theta)/sqrt(2)``, ``T- = cos(theta)/sqrt(2)``,
    ``theta = pi/4 ((1+s)(1-beta) + 2 beta H(s))`` inside ``|s| < 1``, 0 outside.
    """
    s = np.asarray(s, dtype=np.float64)
    heaviside = np.heaviside(s, 0.5)
    theta = 0.25 * np.pi * ((1.0 + s) * (1.0 - beta) + 2.0 * beta * heaviside)
    inside = np.abs(s) < 1.0
    tp = np.where(inside, np.sin(theta), 0.0) / np.sqrt(2.0)
    tm = np.where(inside, np.cos(theta), 0.0) / np.sqrt(2.0)
    return tp, tm


def mft_matrix(freq_lod: np.ndarray, pos_m: np.ndarray, diameter: float, sign: int) -> np.ndarray:
    """``exp(sign 2 pi i f x / D)`` with shape ``(len(freq), len(pos))``."""
    return np.exp(sign * 2j * np.pi * np.outer(freq_lod, pos_m) / diameter)


# --------------------------------------------------------------------------
# Sensor
# --------------------------------------------------------------------------


class ReferenceODWFS:
    """Reference g-ODWFS: pupil phase -> 4 pupil images -> normalised differences."""

    def __init__(self, params: Params | None = None, **overrides: Any):
        p = params if params is not None else Params()
        if overrides:
            p = Params(**{**p.__dict__, **overrides})
        self.params = p
        n, no, d = p.pupil_pixels, p.output_pixels, p.diameter_m
        self.pupil_mask = circular_mask(n, d)
        self.valid_mask = circular_mask(no, d)
        x_in = pixel_centres(n, d)
        x_out = pixel_centres(no, d)
        u = focal_coordinates(p.filter_halfwidth_lod, p.focal_sampling)
        self.focal_u = u
        q = p.focal_sampling
        # Forward: E_f = F @ E0 @ F.T with F[j, i] = exp(-2 pi i u_j x_i / D).
        self._fwd = mft_matrix(u, x_in, d, -1)
        # Inverse: E_out = G @ E_f @ G.T with G[i', j] = exp(+2 pi i x'_i u_j / D).
        self._inv = mft_matrix(x_out, u, d, +1)
        # Photometric scale so that images are fractions of the input light.
        # In units x/D and u (lambda/D) the continuous transforms are unitary.
        # With the unit-power pixel field e0 (sum |e0|^2 = 1) the continuous
        # field is e = N e0 (so that sum |e|^2 / N^2 = 1); the forward MFT
        # carries dx dy = 1/N^2, the inverse du dv = 1/q^2, and the power of an
        # output pixel is |e'|^2 / n_out^2.  Net: |MFT^-1(T MFT(e0))|^2 / (N q^2 n_out)^2.
        self._scale = 1.0 / (n * q * q * no) ** 2
        s = u / p.filter_halfwidth_lod
        tp, tm = filter_profiles(s, p.beta)
        inside = (np.abs(s) < 1.0).astype(np.float64)
        # Filters on the focal grid, indexed [v, u]; the orthogonal coordinate
        # only enters through the |.| < 1 support.
        self.filters = np.stack(
            [
                np.outer(inside, tp),  # x+ : depends on u (columns)
                np.outer(inside, tm),  # x-
                np.outer(tp, inside),  # y+ : depends on v (rows)
                np.outer(tm, inside),  # y-
            ]
        )

    # ---------------------------------------------------------------- focal
    def focal_field(self, phase: np.ndarray, amplitude: np.ndarray | None = None) -> np.ndarray:
        """Focal field ``E_f[v, u] = sum e0 exp(-2 pi i (u x + v y) / D)``, e0 of unit power."""
        p = self.params
        n = p.pupil_pixels
        phase = np.asarray(phase, dtype=np.float64)
        if phase.shape != (n, n):
            raise ValueError(f"phase must be ({n}, {n}), got {phase.shape}")
        a = (
            self.pupil_mask.astype(np.float64)
            if amplitude is None
            else np.asarray(amplitude, float)
        )
        e0 = a * np.exp(1j * phase)
        power = np.sum(np.abs(e0) ** 2)
        e0 = e0 / np.sqrt(power)  # sum |e0|^2 = 1
        return self._fwd @ e0 @ self._fwd.T  # un-normalised MFT (scale applied later)

    def pupil_images(self, phase: np.ndarray, amplitude: np.ndarray | None = None) -> np.ndarray:
        """``(4, n_out, n_out)`` images x+, x-, y+, y- (fractions of input light per pixel)."""
        ef = self.focal_field(phase, amplitude)
        out = np.empty((4, self.params.output_pixels, self.params.output_pixels))
        for k in range(4):
            e = self._inv @ (ef * self.filters[k]) @ self._inv.T
            out[k] = (np.abs(e) ** 2) * self._scale
        return out

    def normalised_differences(self, images: np.ndarray) -> np.ndarray:
        return normalised_differences(images, self.valid_mask)

    def measure_phase(self, phase: np.ndarray) -> np.ndarray:
        """``(2, n_out, n_out)`` float64 normalised differences (noise-free)."""
        return self.normalised_differences(self.pupil_images(phase))

    # ---------------------------------------------------------------- DM
    @property
    def actuator_positions(self) -> np.ndarray:
        p = self.params
        return actuator_positions(p.actuators_across, p.diameter_m)

    @property
    def num_actuators(self) -> int:
        return len(self.actuator_positions)

    def dm_phase(self, coeffs: np.ndarray) -> np.ndarray:
        p = self.params
        return dm_phase(
            coeffs,
            p.pupil_pixels,
            p.diameter_m,
            p.actuators_across,
            p.influence_sigma_pitch,
            p.influence_cutoff_pitch,
        )

    def measure(self, coeffs: np.ndarray) -> np.ndarray:
        return self.measure_phase(self.dm_phase(coeffs))


def normalised_differences(images: np.ndarray, valid_mask: np.ndarray) -> np.ndarray:
    """``(2, n, n)``: ``(I+ - I-) / (I+ + I-)`` for x and y; 0 where invalid."""
    images = np.asarray(images, dtype=np.float64)
    out = np.zeros((2,) + images.shape[1:], dtype=np.float64)
    for k in range(2):
        ip, im = images[2 * k], images[2 * k + 1]
        tot = ip + im
        ok = valid_mask & (tot > 0)
        out[k][ok] = (ip[ok] - im[ok]) / tot[ok]
    return out


# Functional forms with explicit parameters ---------------------------------


def pupil_images(phase: np.ndarray, params: Params | None = None, **kw: Any) -> np.ndarray:
    return ReferenceODWFS(params, **kw).pupil_images(phase)


def measure_phase(phase: np.ndarray, params: Params | None = None, **kw: Any) -> np.ndarray:
    return ReferenceODWFS(params, **kw).measure_phase(phase)
