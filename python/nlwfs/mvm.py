"""The linear MVM reconstructor (Landman & Haffert 2020, section 2.1): push-pull interaction
matrix, Tikhonov inverse ``R = (A^T A + alpha I)^-1 A^T`` with alpha chosen by a validation sweep,
and a fast, allocation-free apply (fp32, or int16 / int8 storage) in Rust.

Shapes: ``R`` is ``(n_act, n_meas)``; measurement vectors are the valid pixels of the x then y
normalised-difference maps (``Simulator.to_vector``); coefficients are radians per influence
function.
"""

from __future__ import annotations

import os
import stat
import threading
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _native
from ._args import integer
from ._args import photons as photons_arg
from ._memory import require
from .config import Config
from .simulator import Simulator

__all__ = ["Mvm"]


#: Largest MVM file :meth:`Mvm.load` reads (bytes).
MAX_FILE_BYTES = 2 << 30


class Mvm:
    """Matrix-vector-multiply reconstructor ``c_hat = R s``."""

    name = "MVM"

    def __init__(self, native: Any, config: Config, simulator: Simulator | None = None) -> None:
        # Issue #27, item 5: from 4 threads, 29-74 % of calls raised "called concurrently on
        # one FastMvm"; calls now take turns on this lock (uncontended: 0.25 us on an AMD EPYC
        # Zen 3, timeit).
        self._lock = threading.Lock()
        self._m = native
        self.config = config
        self._sim = simulator

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def calibrate(
        cls,
        simulator: Simulator,
        photons: float | None | str = "config",
        seed: int = 0,
        n_val: int = 1000,
        rms_range: tuple[float, float] | None = None,
        alphas: ArrayLike | None = None,
    ) -> Mvm:
        """Interaction matrix (noiseless push-pull of ``config.push_rad``) and the alpha with the
        lowest mean squared coefficient error on ``n_val`` random DM shapes (coefficients
        ``N(0, sigma^2)``, sigma log-uniform in ``rms_range``) measured with ``photons``.

        Defaults follow the paper: 20 alphas log-spaced over 1e-5..1e5, RMS below 0.3 rad (all
        RMS up to 5 rad for beta = 0), the configured photon noise."""
        if not isinstance(simulator, Simulator):
            raise ValueError(f"`simulator` must be an nlwfs.Simulator, got {type(simulator)}")
        cfg = simulator.config
        ph = photons_arg(photons, cfg)
        seed = integer("seed", seed)
        # n_val validation shapes of n_meas floats each: 1e6 is ~26 GB at paper size (2**62
        # overflowed a capacity in faer, issue #27 item 8).
        n_val = integer("n_val", n_val, 1, 1_000_000)
        lo, hi = rms_range if rms_range is not None else (0.003, 5.0 if cfg.beta == 0 else 0.3)
        if not (0 < lo <= hi):
            raise ValueError(f"`rms_range` must satisfy 0 < lo <= hi, got {rms_range!r}")
        al = None
        if alphas is not None:
            al = [float(a) for a in np.asarray(alphas, dtype=float).ravel()]
            if not al or any(not np.isfinite(a) or a < 0 for a in al):
                raise ValueError("`alphas` must be finite non-negative numbers")
        nm, na = simulator.num_measurements, simulator.num_actuators
        # float64: the validation set and its products, the interaction matrix and the
        # reconstructor with their factorisation.
        require(8 * (2 * n_val * (nm + 2 * na) + 4 * nm * na + 3 * na * na), "Mvm.calibrate")
        native = _native.Mvm.calibrate(
            simulator._sim,
            None if ph is None else float(ph),
            seed,
            n_val,
            float(lo),
            float(hi),
            float(cfg.push_rad),
            al,
        )
        return cls(native, cfg, simulator)

    @classmethod
    def from_interaction_matrix(
        cls, a: ArrayLike, alpha: float, config: Config, precision: str = "fp32"
    ) -> Mvm:
        """An MVM from a given interaction matrix ``(n_meas, n_act)`` and alpha, applied at
        ``precision`` (see :meth:`load`; one thread)."""
        arr = np.ascontiguousarray(a, dtype=np.float32)
        if arr.ndim != 2 or not np.all(np.isfinite(arr)):
            raise ValueError("`a` must be a finite 2-D (n_meas, n_act) array")
        sim = Simulator(config)  # ~3 ms at paper size: the shapes the config implies
        want = (sim.num_measurements, sim.num_actuators)
        if arr.shape != want:
            raise ValueError(
                f"interaction matrix is {arr.shape[0]} x {arr.shape[1]}, but config "
                f"{config.name!r} (hash {config.hash()}) has {want[0]} measurements x {want[1]} "
                "actuators"
            )
        native = _native.Mvm.from_interaction_matrix(
            arr, float(alpha), config.core_json(), str(precision)
        )
        return cls(native, config, sim)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        config: Config | None = None,
        precision: str = "fp32",
        threads: int = 1,
    ) -> Mvm:
        """Load a saved MVM. With ``config``, a file calibrated for another system is refused
        (``ValueError`` naming the differing fields). ``precision``: 'fp32', 'int16' (within
        ~1e-4 of fp32), 'int16-factored' (``G^-1 (A^T s)`` with ``G = A^T A + alpha I``: the
        sparse part of ``A`` in int16 (its far tail in int8, the same integers) and ``G^-1`` in
        fp32, 4.7 MB instead of 11 MB streamed per
        frame at paper size, 5.3e-4 relative RMS from fp32 on noisy frames
        (``examples/mvm_factored.rs``, 2-core Sapphire Rapids VM, 2026-12-14; other inputs, e.g.
        ``benchmarks/mvm_apply.py``'s, can give more); one thread; the fastest accurate choice for
        closed-loop runs) or 'int8' (~5 % error); ``threads``: 1 or 2 (a persistent worker
        thread computes half the rows; dense precisions only)."""
        p = os.fspath(path)
        if not os.path.exists(p):
            raise FileNotFoundError(f"no MVM file at {p}")
        st = os.stat(p)
        # Issue #27, item 13: no size cap before (a 20 GB sparse file or /dev/zero was read
        # until memory ran out). A paper-size MVM is ~70 MB; the CNN loader caps at 2 GiB too.
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{p} is not a regular file")
        if st.st_size > MAX_FILE_BYTES:
            raise ValueError(
                f"{p} is {st.st_size / 2**30:.1f} GiB, more than an MVM file may be "
                f"({MAX_FILE_BYTES / 2**30:.0f} GiB)"
            )
        native = _native.Mvm.load(
            p, None if config is None else config.core_json(), precision, int(threads)
        )
        stored = native.config_json
        cfg = config if config is not None else (Config.from_json(stored) if stored else None)
        if cfg is None:
            raise ValueError(f"{p} records no config")
        # Issue #27, item 17: the stored config must agree with the matrix it describes.
        sim = Simulator(cfg)
        got = (native.num_measurements, native.num_actuators)
        want = (sim.num_measurements, sim.num_actuators)
        if got != want:
            raise ValueError(
                f"{p}: its matrix is for {got[0]} measurements x {got[1]} actuators, but its "
                f"config gives {want[0]} x {want[1]}; the file is inconsistent"
            )
        return cls(native, cfg, sim)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Save R, A, alpha, the sweep and the config (safetensors with metadata), replacing a
        regular file at ``path``; a symbolic link, FIFO, device or folder there is refused
        (``ValueError``; issue #27, item 9: a FIFO or ``/dev/full`` was replaced before)."""
        p = os.fspath(path)
        if os.path.islink(p):
            raise ValueError(f"{p} is a symbolic link: save to its target path instead")
        if os.path.exists(p) and not stat.S_ISREG(os.stat(p).st_mode):
            raise ValueError(f"{p} exists and is not a regular file; refusing to replace it")
        self._m.save(p)

    # -- properties ---------------------------------------------------------------------------
    @property
    def alpha(self) -> float:
        return self._m.alpha

    @property
    def matrix(self) -> NDArray[np.float32]:
        """The reconstruction matrix R, ``(n_act, n_meas)`` float32."""
        return self._m.matrix

    @property
    def interaction_matrix(self) -> NDArray[np.float64]:
        """The interaction matrix A, ``(n_meas, n_act)`` (per radian)."""
        return self._m.interaction_matrix

    @property
    def sweep(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """``(alphas, mse)`` of the calibration sweep (rad^2), or None."""
        s = self._m.sweep
        return None if s is None else (np.asarray(s[0]), np.asarray(s[1]))

    @property
    def num_actuators(self) -> int:
        return self._m.num_actuators

    @property
    def num_measurements(self) -> int:
        return self._m.num_measurements

    @property
    def precision(self) -> str:
        return self._m.precision

    @property
    def threads(self) -> int:
        """Threads of :meth:`reconstruct` (closed-loop runs use one each)."""
        return int(self._m.threads)

    @property
    def weight_bytes(self) -> int:
        """Bytes of stored matrices :meth:`reconstruct` reads per call (at its precision)."""
        return int(self._m.weight_bytes)

    @property
    def config_hash(self) -> str:
        return self.config.hash()

    def __repr__(self) -> str:
        return (
            f"Mvm({self.num_actuators} x {self.num_measurements}, alpha={self.alpha:.3g}, "
            f"{self.precision})"
        )

    # -- reconstruction -----------------------------------------------------------------------
    def _vectors(self, s: ArrayLike, batch: bool) -> NDArray[np.float32]:
        a = np.asarray(s)
        nm = self.num_measurements
        m = self.config.output_pixels
        if a.dtype.kind not in "fiu":
            raise ValueError(f"measurements must be numeric, got dtype {a.dtype}")
        single = (nm,) if not batch else None
        if batch:
            if a.ndim == 2 and a.shape[1] == nm:
                v = a
            elif a.ndim == 4 and a.shape[1:] == (2, m, m):
                v = self._simulator().to_vector(a)
            else:
                raise ValueError(
                    f"expected (B, {nm}) vectors or (B, 2, {m}, {m}) maps, got {a.shape}"
                )
        else:
            if a.shape == single:
                v = a
            elif a.shape == (2, m, m):
                v = self._simulator().to_vector(a)
            else:
                raise ValueError(f"expected a ({nm},) vector or a (2, {m}, {m}) map, got {a.shape}")
        # NaN and infinities are rejected by the native applier (ValueError "non-finite value
        # in `s`"), which scans the input anyway: no second pass here (~7 us at paper size).
        return np.ascontiguousarray(v, dtype=np.float32)

    def _simulator(self) -> Simulator:
        if self._sim is None:
            self._sim = Simulator(self.config)
        return self._sim

    def reconstruct(self, s: ArrayLike) -> NDArray[np.float32]:
        """``c_hat = R s`` for one frame: a ``(n_meas,)`` vector or a ``(2, m, m)`` map.
        Safe to call from several threads: calls on one ``Mvm`` take turns (its native
        applier owns one set of scratch buffers); give each thread its own ``Mvm.load`` for
        parallel calls."""
        v = self._vectors(s, batch=False)
        with self._lock:
            return self._m.apply(v)[0]

    def reconstruct_batch(self, s: ArrayLike) -> NDArray[np.float32]:
        """``c_hat`` ``(B, n_act)`` for ``(B, n_meas)`` vectors or ``(B, 2, m, m)`` maps (thread
        safe, as :meth:`reconstruct`)."""
        v = self._vectors(s, batch=True)
        with self._lock:
            return self._m.apply(v)

    def _native_loop_reconstructor(self, config: Config) -> tuple[str, Any]:
        if config.sensor_hash() != self.config.sensor_hash():
            raise ValueError(
                "this MVM was calibrated for another sensor/DM/noise configuration "
                f"(sensor hash {self.config.sensor_hash()} vs {config.sensor_hash()})"
            )
        return "mvm", self._m
