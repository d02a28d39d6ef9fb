"""Lazy, memory-bounded, deterministic batches from an nlwfs dataset store.

Any object with the attributes of ``nlwfs.dataset.open(path)`` works: ``.measurements``
(N, 2, n, n) float32 and ``.coefficients`` (N, M) float32 lazy arrays that return numpy when
indexed with a slice or a sorted integer array, ``.train_indices``, ``.val_indices``,
``.metadata`` (with "config_hash") and ``.config`` (an ``nlwfs.Config``).

The training split is read in blocks of at most ``block_bytes`` of measurements (the
sorted training indices cut into consecutive runs). With everything in one block (the quick
preset: 16,000 x 8 KiB = 125 MiB) an epoch is a full random permutation; otherwise each epoch
permutes the order of the blocks and the samples inside each block, and the next block is read in a
background thread while the current one trains. Memory stays at about three blocks. Orders come
from ``numpy.random.default_rng([seed, epoch])`` only, so a resumed epoch sees the same batches.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from .mvm import MvmMatrix, check_config_hash

__all__ = ["MODES", "Batch", "TrainingData", "open_dataset"]

MODES = ("cnn", "cnn+mvm")
DEFAULT_BLOCK_BYTES = 256 << 20


@dataclass
class Batch:
    x: np.ndarray  # (B, 2, n, n) float32 input
    target: np.ndarray  # (B, M) float32: c (cnn) or c - R s (cnn+mvm)
    c_power: np.ndarray  # (B,) float32: <c^2> over modes (the loss denominator, without eps)


def open_dataset(path: str | os.PathLike) -> Any:
    try:
        from nlwfs import dataset as nlwfs_dataset  # type: ignore[attr-defined]
    except ImportError as e:
        raise ValueError(f"nlwfs.dataset is not available to open {path}: {e}") from e
    if not os.path.exists(path):
        raise FileNotFoundError(f"dataset {path} does not exist")
    return nlwfs_dataset.open(str(path))


def _sorted_unique(a: Any, name: str, n: int) -> np.ndarray:
    idx = np.asarray(a, dtype=np.int64).ravel()
    if idx.size == 0:
        raise ValueError(f"dataset {name} is empty")
    idx = np.unique(idx)
    if idx[0] < 0 or idx[-1] >= n:
        raise ValueError(f"dataset {name} out of range [0, {n})")
    return idx


def _read(arr: Any, idx: np.ndarray) -> np.ndarray:
    """Rows ``idx`` (sorted) of a lazy array: a slice when they are consecutive."""
    if idx[-1] - idx[0] + 1 == idx.size:
        out = arr[int(idx[0]) : int(idx[-1]) + 1]
    else:
        out = arr[idx]
    return np.ascontiguousarray(np.asarray(out), dtype=np.float32)


class TrainingData:
    """Batches for one mode from a dataset-like object (see the module docstring)."""

    def __init__(
        self,
        dataset: Any,
        mode: str = "cnn",
        mvm: MvmMatrix | None = None,
        block_bytes: int = DEFAULT_BLOCK_BYTES,
        prefetch: bool = True,
    ) -> None:
        if isinstance(dataset, str | os.PathLike):
            dataset = open_dataset(dataset)
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.dataset = dataset
        self.mode = mode
        self.prefetch = bool(prefetch)
        meas, coef = dataset.measurements, dataset.coefficients
        if len(meas.shape) != 4 or meas.shape[1] != 2 or meas.shape[2] != meas.shape[3]:
            raise ValueError(f"measurements must be (N, 2, n, n), got {tuple(meas.shape)}")
        if len(coef.shape) != 2 or coef.shape[0] != meas.shape[0]:
            raise ValueError(
                f"coefficients must be (N, M) with N = {meas.shape[0]}, got {tuple(coef.shape)}"
            )
        self.num_samples = int(meas.shape[0])
        self.n = int(meas.shape[2])
        self.num_modes = int(coef.shape[1])

        # Configuration and its hash: the metadata's must agree with the config's.
        self.config = getattr(dataset, "config", None)
        meta = dict(getattr(dataset, "metadata", {}) or {})
        if self.config is None and "config" in meta:
            from nlwfs import Config

            self.config = Config.from_json(meta["config"])
        if self.config is None:
            raise ValueError("dataset has no config (neither .config nor metadata['config'])")
        self.config_hash = str(self.config.hash())
        stored = meta.get("config_hash")
        if stored is not None and str(stored) != self.config_hash:
            raise ValueError(
                f"dataset metadata config_hash {stored} does not match its config's hash "
                f"{self.config_hash}"
            )
        if self.config.output_pixels != self.n:
            raise ValueError(
                f"dataset images are {self.n} px but its config has output_pixels "
                f"{self.config.output_pixels}"
            )
        self.dataset_seed = meta.get("seed")

        self.train_indices = _sorted_unique(dataset.train_indices, "train_indices", len(self))
        self.val_indices = _sorted_unique(dataset.val_indices, "val_indices", len(self))
        if np.intersect1d(self.train_indices, self.val_indices).size:
            raise ValueError("dataset train and validation indices overlap")

        # MVM: R scattered onto the full map layout, so that R @ to_vector(s) == R_map @ s.ravel().
        self.mvm = mvm
        self._r_map_t: np.ndarray | None = None
        if mode == "cnn+mvm":
            if mvm is None:
                raise ValueError("mode cnn+mvm needs an MVM (--mvm)")
            check_config_hash(self.config_hash, mvm)
            if mvm.num_modes != self.num_modes:
                raise ValueError(
                    f"MVM has {mvm.num_modes} modes, the dataset {self.num_modes} coefficients"
                )
            from nlwfs import Simulator

            sim = Simulator(self.config)
            if mvm.num_measurements != sim.num_measurements:
                raise ValueError(
                    f"MVM expects {mvm.num_measurements} measurements, the configuration "
                    f"gives {sim.num_measurements}"
                )
            r_map = sim.to_map(mvm.matrix).reshape(self.num_modes, -1)  # zeros off valid pixels
            self._r_map_t = np.ascontiguousarray(r_map.T, dtype=np.float32)
        elif mvm is not None:
            check_config_hash(self.config_hash, mvm)

        sample_bytes = 2 * self.n * self.n * 4
        self.block_samples = max(1, int(block_bytes) // sample_bytes)
        t = self.train_indices
        self._blocks = [t[i : i + self.block_samples] for i in range(0, t.size, self.block_samples)]

    def __len__(self) -> int:
        return self.num_samples

    # -- identity -----------------------------------------------------------------------------
    def identity(self) -> dict[str, Any]:
        """What checkpoints record to refuse resuming on other data (JSON-able)."""

        def h(a: np.ndarray) -> str:
            return hashlib.sha256(np.ascontiguousarray(a, "<i8").tobytes()).hexdigest()[:16]

        return {
            "config_hash": self.config_hash,
            "num_samples": self.num_samples,
            "n": self.n,
            "num_modes": self.num_modes,
            "num_train": int(self.train_indices.size),
            "num_val": int(self.val_indices.size),
            "train_indices_sha": h(self.train_indices),
            "val_indices_sha": h(self.val_indices),
            "dataset_seed": None
            if self.dataset_seed is None
            else json.loads(json.dumps(self.dataset_seed, default=str)),
        }

    # -- reading ------------------------------------------------------------------------------
    def load(self, idx: np.ndarray) -> Batch:
        """Inputs and targets of the sorted sample indices ``idx``."""
        x = _read(self.dataset.measurements, idx)
        c = _read(self.dataset.coefficients, idx)
        if x.shape[1:] != (2, self.n, self.n) or c.shape != (idx.size, self.num_modes):
            raise ValueError(f"dataset returned shapes {x.shape}, {c.shape} for {idx.size} rows")
        c_power = np.mean(np.square(c, dtype=np.float64), axis=1).astype(np.float32)
        if self._r_map_t is not None:
            target = c - x.reshape(idx.size, -1) @ self._r_map_t
        else:
            target = c
        return Batch(x, np.ascontiguousarray(target, dtype=np.float32), c_power)

    def num_train_batches(self, batch_size: int) -> int:
        return -(-self.train_indices.size // batch_size)

    def train_batches(self, epoch: int, seed: int, batch_size: int) -> Iterator[Batch]:
        """The batches of one training epoch (every training sample once; full batches except
        possibly the last), deterministic in ``(seed, epoch)``."""
        rng = np.random.default_rng([int(seed), int(epoch)])
        order = rng.permutation(len(self._blocks))
        perms = [rng.permutation(self._blocks[b].size) for b in order]
        carry: Batch | None = None
        with ThreadPoolExecutor(max_workers=1) as pool:
            fut = None
            if self.prefetch:
                fut = pool.submit(self.load, self._blocks[order[0]])
            for k, b in enumerate(order):
                block = fut.result() if fut is not None else self.load(self._blocks[b])
                if self.prefetch and k + 1 < len(order):
                    fut = pool.submit(self.load, self._blocks[order[k + 1]])
                p = perms[k]
                x, t, cp = block.x[p], block.target[p], block.c_power[p]
                del block
                if carry is not None:
                    x = np.concatenate([carry.x, x])
                    t = np.concatenate([carry.target, t])
                    cp = np.concatenate([carry.c_power, cp])
                    carry = None
                full = (x.shape[0] // batch_size) * batch_size
                for i in range(0, full, batch_size):
                    j = i + batch_size
                    yield Batch(x[i:j], t[i:j], cp[i:j])
                if full < x.shape[0]:
                    carry = Batch(x[full:].copy(), t[full:].copy(), cp[full:].copy())
        if carry is not None:
            yield carry

    def eval_batches(self, indices: np.ndarray, batch_size: int) -> Iterator[Batch]:
        """Batches of ``indices`` (sorted) in order, read per block of ``block_samples``."""
        step = max(batch_size, (self.block_samples // batch_size) * batch_size)
        for i in range(0, indices.size, step):
            block = self.load(indices[i : i + step])
            for j in range(0, block.x.shape[0], batch_size):
                k = j + batch_size
                yield Batch(block.x[j:k], block.target[j:k], block.c_power[j:k])
