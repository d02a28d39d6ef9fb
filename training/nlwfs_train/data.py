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
The ``cnn+mvm`` targets ``c - R s`` are computed once per sample and cached (``N x M`` float32).

``ResidentData`` is the fast path the training loop takes when the split fits: every training
and validation sample read from the store once (in blocks) into memory, on the GPU when training
on one and it fits there, with the targets and ``<c^2>`` computed once at load; an epoch is then
one global permutation (the same one the single-block stream gives) and batches are gathered
where the data lives.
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

__all__ = [
    "MODES",
    "Batch",
    "ResidentData",
    "TensorBatch",
    "TrainingData",
    "available_memory",
    "epoch_permutation",
    "open_dataset",
]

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

        # cnn+mvm targets computed once per sample (rows filled as they are first read).
        self._target_cache: np.ndarray | None = None
        self._target_known: np.ndarray | None = None
        if self._r_map_t is not None:
            self._target_cache = np.empty((self.num_samples, self.num_modes), np.float32)
            self._target_known = np.zeros(self.num_samples, bool)

        sample_bytes = 2 * self.n * self.n * 4
        self.sample_bytes = sample_bytes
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
    def read(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Measurements ``(B, 2, n, n)`` and coefficients ``(B, M)`` (float32) of the sorted
        sample indices ``idx``, as stored."""
        x = _read(self.dataset.measurements, idx)
        c = _read(self.dataset.coefficients, idx)
        if x.shape[1:] != (2, self.n, self.n) or c.shape != (idx.size, self.num_modes):
            raise ValueError(f"dataset returned shapes {x.shape}, {c.shape} for {idx.size} rows")
        return x, c

    def targets(self, x: np.ndarray, c: np.ndarray) -> np.ndarray:
        """The training target of samples ``(x, c)``: ``c`` (cnn) or ``c - R s`` (cnn+mvm)."""
        if self._r_map_t is None:
            return c
        return np.ascontiguousarray(c - x.reshape(x.shape[0], -1) @ self._r_map_t, np.float32)

    def load(self, idx: np.ndarray) -> Batch:
        """Inputs and targets of the sorted sample indices ``idx`` (cnn+mvm targets from the
        cache where this sample was read before)."""
        x, c = self.read(idx)
        c_power = np.mean(np.square(c, dtype=np.float64), axis=1).astype(np.float32)
        if self._target_cache is not None and self._target_known is not None:
            if self._target_known[idx].all():
                target = self._target_cache[idx]
            else:
                target = self.targets(x, c)
                self._target_cache[idx] = target
                self._target_known[idx] = True
        else:
            target = c
        return Batch(x, np.ascontiguousarray(target, dtype=np.float32), c_power)

    def resident_bytes(self) -> int:
        """Host bytes that :class:`ResidentData` needs for the training and validation split."""
        rows = int(self.train_indices.size + self.val_indices.size)
        return rows * (self.sample_bytes + 4 * self.num_modes + 4)

    def num_train_batches(self, batch_size: int) -> int:
        return -(-self.train_indices.size // batch_size)

    def train_batches(self, epoch: int, seed: int, batch_size: int) -> Iterator[Batch]:
        """The batches of one training epoch (every training sample once; full batches except
        possibly the last), deterministic in ``(seed, epoch)``."""
        order, perms = _block_orders(len(self._blocks), [b.size for b in self._blocks], epoch, seed)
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


def _block_orders(
    num_blocks: int, sizes: list[int], epoch: int, seed: int
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The block order and the permutation inside each block of one epoch."""
    rng = np.random.default_rng([int(seed), int(epoch)])
    order = rng.permutation(num_blocks)
    return order, [rng.permutation(sizes[b]) for b in order]


def epoch_permutation(num_train: int, epoch: int, seed: int) -> np.ndarray:
    """The global sample order of one epoch over ``num_train`` training samples: the order the
    single-block stream gives (``TrainingData.train_batches`` when one block holds the split)."""
    return _block_orders(1, [int(num_train)], epoch, seed)[1][0]


def available_memory() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` in bytes (None where it cannot be read)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


@dataclass
class TensorBatch:
    x: Any  # torch.Tensor (B, 2, n, n) float32 on the training device
    target: Any  # torch.Tensor (B, M) float32
    c_power: Any  # torch.Tensor (B,) float32
    #: Rows of the global batch this is a share of (0: this batch is the whole of it).
    global_size: int = 0

    @property
    def size(self) -> int:
        return int(self.x.shape[0])


class ResidentData:
    """The training and validation split of a :class:`TrainingData` read once into memory.

    ``place`` is where the tensors live: the training device (``cuda``: batches gathered on the
    GPU, no host traffic per step) or the host (``cpu``; with a CUDA ``device`` each gathered
    batch is pinned and copied asynchronously). Reads go through ``data.read`` in blocks of
    ``data.block_samples``, so the store is never asked for more than one block at a time;
    targets and ``<c^2>`` are computed per block as it arrives (on the GPU for a GPU place).
    """

    def __init__(self, data: TrainingData, device: Any, place: Any, progress: bool = False) -> None:
        import torch

        self.data = data
        self.device = torch.device(device)
        self.place = torch.device(place)
        self.num_modes = data.num_modes
        self.train = self._load(data.train_indices, progress)
        self.val = self._load(data.val_indices, progress)

    @property
    def num_train(self) -> int:
        return int(self.train[0].shape[0])

    @property
    def num_val(self) -> int:
        return int(self.val[0].shape[0])

    def _load(self, idx: np.ndarray, progress: bool) -> tuple[Any, Any, Any]:
        import torch

        d, n, m = self.data, self.data.n, self.data.num_modes
        x = torch.empty((idx.size, 2, n, n), dtype=torch.float32, device=self.place)
        t = torch.empty((idx.size, m), dtype=torch.float32, device=self.place)
        cp = torch.empty((idx.size,), dtype=torch.float32, device=self.place)
        r_t = None
        if d._r_map_t is not None and self.place.type != "cpu":
            r_t = torch.from_numpy(d._r_map_t).to(self.place)
        step = d.block_samples
        for i in range(0, idx.size, step):
            xb, cb = d.read(idx[i : i + step])
            rows = slice(i, i + xb.shape[0])
            cpb = np.mean(np.square(cb, dtype=np.float64), axis=1).astype(np.float32)
            cp[rows] = torch.from_numpy(cpb)
            if r_t is None:
                x[rows] = torch.from_numpy(xb)
                t[rows] = torch.from_numpy(d.targets(xb, cb))
            else:  # on the GPU: c - s R^T there
                xg = torch.from_numpy(xb).to(self.place)
                x[rows] = xg
                t[rows] = torch.from_numpy(cb).to(self.place) - xg.reshape(xb.shape[0], -1) @ r_t
        return x, t, cp

    def _gather(self, part: tuple[Any, Any, Any], rows: Any, global_size: int = 0) -> TensorBatch:

        x, t, cp = part
        if isinstance(rows, slice):
            xb, tb, cb = x[rows], t[rows], cp[rows]
        else:  # an index tensor on self.place
            xb, tb, cb = x.index_select(0, rows), t.index_select(0, rows), cp.index_select(0, rows)
        if self.place != self.device:  # host-resident split, GPU training: via pinned memory
            xb, tb, cb = (a.pin_memory().to(self.device, non_blocking=True) for a in (xb, tb, cb))
        return TensorBatch(xb, tb, cb, global_size)

    def num_train_batches(self, batch_size: int) -> int:
        return -(-self.num_train // batch_size)

    def train_batches(
        self, epoch: int, seed: int, batch_size: int, rank: int = 0, world: int = 1
    ) -> Iterator[TensorBatch]:
        """This rank's share of every global batch of one epoch (global batches of
        ``batch_size`` in the order of :func:`epoch_permutation`, each cut into ``world``
        near-equal consecutive parts; a last batch smaller than ``world`` is dropped)."""
        import torch

        # The order goes where the data is once per epoch: no host-to-device copy per batch
        # (on a GPU that copy would wait for the queued work and stall the pipeline).
        perm = torch.from_numpy(epoch_permutation(self.num_train, epoch, seed)).to(self.place)
        for i in range(0, self.num_train, batch_size):
            total = min(batch_size, self.num_train - i)
            lo, hi = i, i + total
            if world > 1:
                if total < world:
                    return
                a, b = _share(total, rank, world)
                lo, hi = i + a, i + b
            yield self._gather(self.train, perm[lo:hi], total)

    def val_batches(self, batch_size: int, rank: int = 0, world: int = 1) -> Iterator[TensorBatch]:
        """This rank's consecutive share of the validation split, in order."""
        lo, hi = _share(self.num_val, rank, world)
        for i in range(lo, hi, batch_size):
            yield self._gather(self.val, slice(i, min(hi, i + batch_size)))


def _share(n: int, rank: int, world: int) -> tuple[int, int]:
    """Rows ``[lo, hi)`` of ``n`` that rank ``rank`` of ``world`` takes (near-equal parts)."""
    base, extra = divmod(n, world)
    lo = rank * base + min(rank, extra)
    return lo, lo + base + (1 if rank < extra else 0)
