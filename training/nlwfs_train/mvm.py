"""The MVM reconstruction matrix used by the ``cnn+mvm`` mode, with its identity.

``R`` (M x n_meas float32) acts on the valid-pixel measurement vector ``Simulator.to_vector(s)``:
``c_lin = R @ to_vector(s)``. Accepted sources (``load_mvm``):

- an ``nlwfs.Mvm`` (or any object with ``.matrix`` and ``.config_hash``);
- a path that ``nlwfs.Mvm.load`` reads (when nlwfs provides it);
- ``.npz`` with arrays ``matrix`` and ``config_hash`` (a 0-d string array);
- ``.safetensors`` with one tensor (or one named ``matrix``/``R``/``reconstructor``) and a
  ``config_hash`` metadata entry;
- ``.npy`` or a numpy array, with ``config_hash`` given explicitly.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["MvmMatrix", "check_config_hash", "load_mvm"]


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def matrix_sha256(matrix: np.ndarray) -> str:
    """SHA-256 of the C-order little-endian float32 bytes of the matrix (format independent)."""
    a = np.ascontiguousarray(matrix, dtype="<f4")
    return hashlib.sha256(a.tobytes()).hexdigest()


@dataclass(frozen=True)
class MvmMatrix:
    matrix: np.ndarray  # (M, n_meas) float32
    config_hash: str
    source: str  # file path or "array"
    file_sha256: str | None = None

    @property
    def num_modes(self) -> int:
        return int(self.matrix.shape[0])

    @property
    def num_measurements(self) -> int:
        return int(self.matrix.shape[1])

    def identity(self) -> dict[str, Any]:
        """What a trained model records about its MVM (JSON-able)."""
        return {
            "source": self.source,
            "file_sha256": self.file_sha256,
            "matrix_sha256": matrix_sha256(self.matrix),
            "shape": list(self.matrix.shape),
            "config_hash": self.config_hash,
        }


def _from_matrix(matrix: Any, config_hash: Any, source: str, file_sha: str | None) -> MvmMatrix:
    m = np.ascontiguousarray(np.asarray(matrix), dtype=np.float32)
    if m.ndim != 2:
        raise ValueError(f"MVM matrix must be 2-D (modes x measurements), got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("MVM matrix contains NaN or infinite values")
    if config_hash is None or str(config_hash) == "":
        raise ValueError(
            f"MVM from {source} carries no config hash; pass it explicitly "
            "(--mvm-config-hash / config_hash=...)"
        )
    return MvmMatrix(m, str(config_hash), source, file_sha)


def load_mvm(obj: Any, config_hash: str | None = None) -> MvmMatrix:
    """An :class:`MvmMatrix` from any supported source (see the module docstring).

    ``config_hash`` is required for a bare array / ``.npy``; for other sources it must agree with
    the stored one when given."""
    if isinstance(obj, MvmMatrix):
        mvm = obj
    elif isinstance(obj, np.ndarray):
        mvm = _from_matrix(obj, config_hash, "array", None)
    elif hasattr(obj, "matrix") and hasattr(obj, "config_hash"):
        src = str(getattr(obj, "path", None) or type(obj).__name__)
        mvm = _from_matrix(obj.matrix, obj.config_hash, src, None)
    elif isinstance(obj, str | os.PathLike):
        mvm = _load_path(Path(obj), config_hash)
    else:
        raise ValueError(f"cannot read an MVM from {type(obj).__name__}")
    if config_hash is not None and mvm.config_hash != config_hash:
        raise ValueError(
            f"MVM config hash {mvm.config_hash} does not match the given {config_hash}"
        )
    return mvm


def _load_path(path: Path, config_hash: str | None) -> MvmMatrix:
    if not path.exists():
        raise FileNotFoundError(f"MVM file {path} does not exist")
    sha = _sha256_file(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return _from_matrix(np.load(path, allow_pickle=False), config_hash, str(path), sha)
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            if "matrix" not in z:
                raise ValueError(f"{path}: expected an array named 'matrix', found {list(z)}")
            h = str(z["config_hash"]) if "config_hash" in z else config_hash
            return _from_matrix(z["matrix"], h, str(path), sha)
    try:  # the project's own format, when available
        from nlwfs import Mvm  # type: ignore[attr-defined]
    except ImportError:
        Mvm = None
    if Mvm is not None and hasattr(Mvm, "load"):
        m = Mvm.load(str(path))
        return _from_matrix(m.matrix, m.config_hash, str(path), sha)
    if suffix == ".safetensors":
        from safetensors import safe_open

        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            keys = list(f.keys())
            name = next((k for k in ("matrix", "R", "reconstructor") if k in keys), None)
            if name is None and len(keys) == 1:
                name = keys[0]
            if name is None:
                raise ValueError(f"{path}: cannot tell which tensor is the matrix among {keys}")
            matrix = f.get_tensor(name)
        return _from_matrix(matrix, meta.get("config_hash", config_hash), str(path), sha)
    raise ValueError(f"{path}: unknown MVM file type (expected .safetensors, .npz or .npy)")


def check_config_hash(data_hash: str, mvm: MvmMatrix | None, what: str = "dataset") -> None:
    """Refuse (ValueError) an MVM calibrated for another configuration than the data."""
    if mvm is not None and mvm.config_hash != data_hash:
        raise ValueError(
            f"config hash mismatch: {what} has {data_hash}, MVM ({mvm.source}) has "
            f"{mvm.config_hash}; calibrate the MVM on the same configuration"
        )
