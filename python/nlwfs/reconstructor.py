"""The real-time reconstructor: MVM, CNN or CNN+MVM (Landman & Haffert 2020, sections 2.1-2.3),
running in Rust with all memory allocated when it is built.

- ``mvm``: ``c_hat = R s``;
- ``cnn``: ``c_hat = CNN(s)``;
- ``cnn+mvm``: ``c_hat = R s + CNN(s)``, the CNN trained on the nonlinear residual ``c - R s``.

Input: the ``(2, n, n)`` normalised differences (x then y; what :meth:`Simulator.measure`
returns), or the four raw pupil images ``(4, n, n)`` (x+, x-, y+, y-, e.g. photon counts) from
which the reconstructor forms the normalised differences itself (zero-flux pixels give 0).
Output: DM coefficients in radians per influence function. The CNN comes from
``nlwfs train`` (``training/``'s safetensors export); this module does not import torch.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _native
from .config import Config
from .mvm import Mvm

__all__ = ["Reconstructor"]


def _matrix_sha256(matrix: NDArray[np.float32]) -> str:
    a = np.ascontiguousarray(matrix, dtype="<f4")
    return hashlib.sha256(a.tobytes()).hexdigest()


#: Largest magnitude accepted in a (2, n, n) frame of normalised differences.
MAX_NORMALISED_DIFFERENCE = 1e3


class Reconstructor:
    """A measurement-to-coefficients reconstructor; build it with :meth:`load` or
    :meth:`from_mvm`. Usable as the reconstructor of :func:`nlwfs.closed_loop`."""

    def __init__(self, native: Any, config: Config, mvm: Mvm | None, path: str | None) -> None:
        self._r = native
        self.config = config
        self.mvm = mvm
        self.path = path

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def load(
        cls,
        model_path: str | os.PathLike[str],
        mvm: Mvm | str | os.PathLike[str] | None = None,
        precision: str = "fp32",
        threads: int = 1,
        check_mvm: bool = True,
    ) -> Reconstructor:
        """Load an exported CNN (``.safetensors`` from ``nlwfs train``).

        ``mvm`` (an :class:`nlwfs.Mvm` or a path to a saved one) is required for a ``cnn+mvm``
        model and must be the one it was trained with: its config hash and, with ``check_mvm``,
        the SHA-256 of its matrix are compared with what the model recorded (``ValueError`` on a
        mismatch). A ``cnn`` model ignores it. ``precision``: ``"fp32"`` or ``"int8"`` (the
        CNN's arithmetic; the MVM keeps the precision it was loaded with, ``"int16-factored"``
        included). ``threads``: 1 or 2 (2 = one persistent worker thread computes the MVM, or
        part of it, while the calling thread runs the CNN; with an ``"int16-factored"`` MVM and
        the int8 CNN the worker then also computes blocks of the CNN's conv3..conv5 and fully
        connected layer, with the same result bits); closed-loop runs use one thread each."""
        p = os.fspath(model_path)
        if not os.path.exists(p):
            raise FileNotFoundError(f"no model file at {p}")
        _check_precision_threads(precision, threads)
        m = _as_mvm(mvm)
        meta = _native.cnn_metadata(p)  # validates the whole file
        config = _model_config(meta, p)
        mode = meta.get("mode", "")
        if mode == "cnn+mvm" and m is None:
            raise ValueError(f"{p} is a cnn+mvm model: pass the MVM it was trained with (mvm=...)")
        if mode == "cnn+mvm" and m is not None:
            if m.config_hash != meta.get("config_hash"):
                raise ValueError(
                    f"the MVM's config hash {m.config_hash} differs from the model's "
                    f"{meta.get('config_hash')!r}: they were made for different systems"
                )
            if check_mvm:
                want = _mvm_record(meta.get("mvm"), p)
                sha = want.get("matrix_sha256")
                if sha and sha != _matrix_sha256(m.matrix):
                    raise ValueError(
                        "this MVM is not the one the model was trained with (matrix SHA-256 "
                        "differs; e.g. another alpha); pass check_mvm=False to combine them anyway"
                    )
        native = _native.Reconstructor(
            config.output_pixels,
            p,
            None if (m is None or mode == "cnn") else m._m,
            precision,
            int(threads),
        )
        return cls(native, config, m if mode == "cnn+mvm" else None, p)

    @classmethod
    def from_mvm(cls, mvm: Mvm | str | os.PathLike[str], threads: int = 1) -> Reconstructor:
        """The MVM alone (``c_hat = R s``) behind the same interface."""
        m = _as_mvm(mvm)
        if m is None:
            raise ValueError("`mvm` is required")
        _check_precision_threads("fp32", threads)
        native = _native.Reconstructor(m.config.output_pixels, None, m._m, "fp32", int(threads))
        return cls(native, m.config, m, None)

    # -- properties ---------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        """``"mvm"``, ``"cnn"`` or ``"cnn+mvm"``."""
        return self._r.mode

    @property
    def name(self) -> str:
        return {"mvm": "MVM", "cnn": "CNN", "cnn+mvm": "CNN+MVM"}.get(self.mode, self.mode)

    @property
    def num_modes(self) -> int:
        return self._r.num_modes

    @property
    def precision(self) -> str:
        return self._r.precision

    @property
    def threads(self) -> int:
        return self._r.threads

    @property
    def image_pixels(self) -> int:
        return self._r.n

    @property
    def config_hash(self) -> str:
        return self.metadata.get("config_hash") or self.config.hash()

    @property
    def metadata(self) -> dict[str, str]:
        """The model file's metadata (empty for an MVM-only reconstructor)."""
        return dict(self._r.metadata)

    def __repr__(self) -> str:
        src = f", {self.path!r}" if self.path else ""
        return (
            f"Reconstructor({self.mode}, {self.num_modes} modes, {self.image_pixels} px, "
            f"{self.precision}, threads={self.threads}{src})"
        )

    # -- reconstruction -----------------------------------------------------------------------
    def _frames(self, frames: ArrayLike, batch: bool) -> tuple[NDArray[np.float32], bool]:
        a = np.asarray(frames)
        n = self.image_pixels
        if a.dtype.kind not in "fiu":
            raise ValueError(f"frames must be numeric, got dtype {a.dtype}")
        lead = a.shape[:1] if batch else ()
        if batch and a.ndim != 4:
            raise ValueError(f"expected (B, 2, {n}, {n}) or (B, 4, {n}, {n}) frames, got {a.shape}")
        if a.shape[len(lead) :] == (2, n, n):
            images = False
        elif a.shape[len(lead) :] == (4, n, n):
            images = True
        else:
            what = "(B, 2|4, n, n)" if batch else "(2|4, n, n)"
            raise ValueError(
                f"expected {what} frames with n = {n} (2: normalised differences, 4: pupil "
                f"images), got {a.shape}"
            )
        if batch and a.shape[0] == 0:
            raise ValueError("empty batch")
        v = np.ascontiguousarray(a, dtype=np.float32)
        big = float(np.max(np.abs(v)))  # one pass: NaN/inf and the magnitude
        if not np.isfinite(big):
            raise ValueError("frames contain NaN or infinite values")
        if not images:
            # Per-pixel normalised differences lie in [-1, 1]; 1e3 leaves room for data
            # normalised another way and catches values like 3e38 (issue #27, item 14).
            if big > MAX_NORMALISED_DIFFERENCE:
                raise ValueError(
                    f"frames hold normalised differences up to {big:.3g} in magnitude; they lie "
                    f"in [-1, 1] (at most {MAX_NORMALISED_DIFFERENCE:g} accepted)"
                )
        return v, images

    def reconstruct(self, frame: ArrayLike) -> NDArray[np.float32]:
        """Coefficients ``(num_modes,)`` float32 for one ``(2, n, n)`` or ``(4, n, n)`` frame."""
        v, images = self._frames(frame, batch=False)
        return _finite(self._r.reconstruct(v, images), frame)[0]

    def reconstruct_batch(self, frames: ArrayLike) -> NDArray[np.float32]:
        """Coefficients ``(B, num_modes)`` for ``(B, 2, n, n)`` or ``(B, 4, n, n)`` frames."""
        v, images = self._frames(frames, batch=True)
        return _finite(self._r.reconstruct(v, images), frames)

    __call__ = reconstruct

    def _native_loop_reconstructor(self, config: Config) -> tuple[str, Any]:
        if config.sensor_hash() != self.config.sensor_hash():
            raise ValueError(
                "this reconstructor was made for another sensor/DM/noise configuration "
                f"(sensor hash {self.config.sensor_hash()} vs {config.sensor_hash()})"
            )
        return "reconstructor", self._r


def _finite(out: NDArray[np.float32], frames: Any) -> NDArray[np.float32]:
    """Issue #27, item 14: finite inputs far outside the sensor's range (e.g. 3e38) overflowed
    to NaN/inf coefficients silently; a check of the outputs (2 us for 848 coefficients on an
    AMD EPYC Zen 3, timeit) makes that a ``ValueError``."""
    if not np.isfinite(out).all():
        big = float(np.max(np.abs(np.asarray(frames, dtype=np.float64))))
        raise ValueError(
            f"the reconstruction overflowed (non-finite coefficients); the input's largest "
            f"magnitude is {big:.3g}, far outside a sensor frame's range"
        )
    return out


def _check_precision_threads(precision: str, threads: int) -> None:
    if precision not in ("fp32", "int8"):
        raise ValueError(f"`precision` must be 'fp32' or 'int8', got {precision!r}")
    if isinstance(threads, bool) or threads not in (1, 2):
        raise ValueError(f"`threads` must be 1 or 2, got {threads!r}")


def _as_mvm(mvm: Mvm | str | os.PathLike[str] | None) -> Mvm | None:
    if mvm is None or isinstance(mvm, Mvm):
        return mvm
    if isinstance(mvm, str | os.PathLike):
        return Mvm.load(mvm)
    raise ValueError(f"`mvm` must be an nlwfs.Mvm, a path or None, got {type(mvm).__name__}")


def _model_config(meta: dict[str, str], path: str) -> Config:
    try:
        return Config.from_json(meta["config"])
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"{path} records no valid nlwfs config ({e})") from None


def _mvm_record(text: Any, path: str) -> dict[str, Any]:
    """The model's ``mvm`` metadata entry (JSON object text, or absent) as a dict; any other
    content is a ``ValueError`` naming the file (issue #27, item 12)."""
    if text is None or text == "":
        return {}
    try:
        rec = json.loads(text)
    except (TypeError, json.JSONDecodeError):
        raise ValueError(f"{path}: metadata 'mvm' is not JSON: {str(text)[:80]!r}") from None
    if rec is None:
        return {}
    if not isinstance(rec, dict):
        raise ValueError(
            f"{path}: metadata 'mvm' must be a JSON object, got {type(rec).__name__} "
            f"{str(text)[:80]!r}"
        )
    sha = rec.get("matrix_sha256")
    if sha is not None and not isinstance(sha, str):
        raise ValueError(f"{path}: metadata 'mvm.matrix_sha256' must be a string, got {sha!r}")
    return rec
