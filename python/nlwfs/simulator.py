"""The simulated system: deformable mirror + g-ODWFS + photon noise (Rust core)."""

from __future__ import annotations

import secrets

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _native
from ._args import U64_MAX, integer
from ._args import photons as photons_arg
from ._memory import require
from .config import Config


def _workspace_bytes(n: int, m: int) -> int:
    """An upper estimate of one sensor workspace (plan, buffers) for an ``n`` px pupil and ``m``
    px images: 35 bytes per pixel of each measured at 2048 / 2048 px (297 MB), doubled."""
    return 70 * (n * n + m * m)


__all__ = ["Simulator"]


def _as_f32(
    x: ArrayLike, name: str, shape: tuple[int, ...], check_finite: bool = True
) -> NDArray[np.float32]:
    """``x`` as a C-contiguous float32 array of ``shape``; ``check_finite=False`` where the Rust
    call checks it anyway (and raises ``ValueError`` naming the input)."""
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"`{name}` must be a real numeric array, got dtype {a.dtype}")
    if a.shape != shape:
        raise ValueError(f"`{name}` must have shape {shape}, got {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if check_finite and not np.all(np.isfinite(a)):
        raise ValueError(f"`{name}` contains NaN or infinite values")
    return a


def _seed(seed: int | None) -> int:
    if seed is None:
        return secrets.randbits(63)
    return integer("seed", seed)


class Simulator:
    """Forward model of one :class:`Config`.

    Shapes: ``n = config.pupil_pixels`` (256), ``m = config.output_pixels`` (64),
    ``n_act = num_actuators`` (848). Phases are radians at the sensing wavelength; DM
    coefficients are radians per unit influence function. Measurements are the normalised
    differences ``(I+ - I-) / (I+ + I-)`` for x and y, zero outside ``valid_mask``.
    Pupil images are upright (see ``crates/core/src/odwfs.rs``).
    """

    def __init__(self, config: Config) -> None:
        if not isinstance(config, Config):
            raise ValueError(f"`config` must be an nlwfs.Config, got {type(config).__name__}")
        self.config = config
        n, m = config.pupil_pixels, config.output_pixels
        require(_workspace_bytes(n, m), f"a Simulator of {n} px pupil, {m} px images")
        self._sim = _native.Simulator(config.core_json())
        self.num_actuators: int = self._sim.num_actuators
        self.num_measurements: int = self._sim.num_measurements
        self.pupil_mask: NDArray[np.bool_] = self._sim.pupil_mask
        self.valid_mask: NDArray[np.bool_] = self._sim.valid_mask
        self.actuator_positions: NDArray[np.float64] = self._sim.actuator_positions
        n, m = config.pupil_pixels, config.output_pixels
        self._phase_shape = (n, n)
        self._map_shape = (2, m, m)

    def __repr__(self) -> str:
        c = self.config
        return (
            f"Simulator({c.name!r}: {c.pupil_pixels} px pupil, {c.output_pixels} px images, "
            f"beta={c.beta:.3g}, {self.num_actuators} actuators, {self.num_measurements} "
            "measurements)"
        )

    def dm_phase(self, coeffs: ArrayLike) -> NDArray[np.float64]:
        """DM phase ``(n, n)`` float64 (rad) for ``coeffs`` ``(n_act,)``."""
        c = _as_f32(coeffs, "coeffs", (self.num_actuators,))
        return self._sim.dm_phase(c)

    def pupil_images(self, phase: ArrayLike) -> NDArray[np.float64]:
        """The four pupil images (x+, x-, y+, y-), ``(4, m, m)`` float64, as fractions of the
        input light, for a pupil ``phase`` ``(n, n)`` (rad). Noiseless."""
        p = _as_f32(phase, "phase", self._phase_shape, check_finite=False)
        return self._sim.pupil_images(p)

    def measure_phase(
        self, phase: ArrayLike, photons: float | None = None, seed: int | None = None
    ) -> NDArray[np.float32]:
        """Normalised differences ``(2, m, m)`` float32 of a pupil ``phase`` ``(n, n)`` (rad).

        ``photons=None`` is noiseless; otherwise Poisson noise for ``photons`` per frame (the
        expected total over the four images, of which the valid pixels are read out) from the
        stream ``seed`` (``None``: fresh entropy, not reproducible)."""
        a = np.asarray(phase)
        if a.dtype == np.float64 and a.shape == self._phase_shape:
            # Converted to float32 in Rust (GIL released), not by numpy.
            p: NDArray[np.float32] | NDArray[np.float64] = np.ascontiguousarray(a)
        else:
            p = _as_f32(a, "phase", self._phase_shape, check_finite=False)
        return self._sim.measure_phase(p, photons_arg(photons), _seed(seed))

    def measure(
        self, coeffs: ArrayLike, photons: float | None = None, seed: int | None = None
    ) -> NDArray[np.float32]:
        """``measure_phase(dm_phase(coeffs))``, without the float64 round trip."""
        c = _as_f32(coeffs, "coeffs", (self.num_actuators,))
        return self._sim.measure(c, photons_arg(photons), _seed(seed))

    def measure_batch(
        self,
        coeffs: ArrayLike,
        photons: float | None = None,
        seed: int | None = None,
        first_index: int = 0,
        extra_phase: ArrayLike | None = None,
    ) -> NDArray[np.float32]:
        """Normalised differences ``(B, 2, m, m)`` for ``coeffs`` ``(B, n_act)``, on all cores with
        the GIL released. Sample ``b`` draws its noise from stream ``first_index + b`` of
        ``seed``, so any split of a batch gives the same bytes. ``extra_phase`` ``(B, n, n)``
        (rad), if given, is added to each DM phase before the sensor (e.g. turbulence beyond
        the DM's reach)."""
        a = np.asarray(coeffs)
        if a.ndim != 2:
            raise ValueError(f"`coeffs` must have shape (B, {self.num_actuators}), got {a.shape}")
        n, m = self.config.pupil_pixels, self.config.output_pixels
        require(
            a.shape[0] * 2 * m * m * 4 + _native.num_threads() * _workspace_bytes(n, m),
            f"measure_batch of {a.shape[0]} frames",
        )
        c = _as_f32(a, "coeffs", (a.shape[0], self.num_actuators))
        # Stream indices first_index .. first_index + B - 1 must not wrap around.
        first_index = integer("first_index", first_index, 0, U64_MAX - max(0, a.shape[0] - 1))
        e = None
        if extra_phase is not None:
            n = self.config.pupil_pixels
            e = _as_f32(extra_phase, "extra_phase", (a.shape[0], n, n))
        return self._sim.measure_batch(c, photons_arg(photons), _seed(seed), first_index, e)

    def to_vector(self, maps: ArrayLike) -> NDArray[np.float32]:
        """Measurement vectors ``(..., num_measurements)`` (valid pixels, x then y) from maps
        ``(..., 2, m, m)``."""
        a = np.ascontiguousarray(maps, dtype=np.float32)
        if a.shape[-3:] != self._map_shape:
            raise ValueError(f"`maps` must end in shape {self._map_shape}, got {a.shape}")
        v = self._sim.map_to_vector(a)
        return v.reshape(a.shape[:-3] + (self.num_measurements,))

    def to_map(self, vectors: ArrayLike) -> NDArray[np.float32]:
        """Maps ``(..., 2, m, m)`` from measurement vectors ``(..., num_measurements)``."""
        a = np.ascontiguousarray(vectors, dtype=np.float32)
        if a.shape[-1:] != (self.num_measurements,):
            raise ValueError(
                f"`vectors` must end in shape ({self.num_measurements},), got {a.shape}"
            )
        m = self._sim.vector_to_map(a)
        return m.reshape(a.shape[:-1] + self._map_shape)
