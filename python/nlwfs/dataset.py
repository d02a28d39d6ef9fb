"""Training sets for the CNN reconstructor: random DM shapes and their noisy g-ODWFS measurements.

Landman & Haffert 2020 (section 3.2) calibrate the CNN on 80,000 simulated pairs split 80/20 into
training and validation. For sample ``i`` of a set made with ``seed``:

- a standard deviation ``sigma_i`` is drawn log-uniform in ``rms_range`` (0.003 to 5 rad);
- every actuator coefficient is drawn from N(0, sigma_i^2) (``coefficients``, float32 ``(M,)``);
- the measurement ``(2, m, m)`` float32 is ``Simulator.measure_batch`` of those coefficients with
  the configured photon noise, noise stream ``i`` of ``seed``;
- optionally (``highorder``, off by default and in the paper), a random fraction of the samples
  also carries turbulence the DM cannot fit (:func:`highorder_phase`: a von Karman screen with
  the spatial frequencies below the DM's cut-off removed) added to the DM phase before the
  sensor; the target stays the DM coefficients. A closed loop's residual is dominated by exactly
  that fitting error, which a CNN trained on DM shapes alone never sees (see the README).

:func:`random_coefficients` is the one place where ``sigma_i`` and the coefficients are drawn. It
seeds a generator per sample from ``SeedSequence([seed, i])``, so a sample depends on
``(seed, i)`` only: any chunk size, any number of workers, and any interruption plus ``resume``
give byte-identical arrays.

Storage: a zarr (format 3) group, one directory::

    zarr.json          attributes["nlwfs_dataset"]: config JSON, config hash, seed, version, ...
    measurements/      float32 (N, 2, m, m)
    coefficients/      float32 (N, M)
    sigma/             float64 (N,)
    train_indices/     int64, sorted;  val_indices/  int64, sorted (seeded 80/20 permutation)
    chunks_done/       int64 (num_chunks,): the completion markers, one file per chunk

Every data array's codec chain ends with a crc32c checksum (zarr's ``Crc32cCodec``, after the
compression; inside a shard, one per inner chunk, and zarr checksums the shard index itself),
so a flipped bit on disk fails the read with a ``ValueError`` naming the array, chunk, samples
and file instead of reading back wrong (issue #27, item 20). The checksum changes the bytes on
disk, not the values. Stores made before it have no checksum and read exactly as before: zarr
takes the codecs from each array's own ``zarr.json``, so the format version stays 1 (a bump
would only make older nlwfs refuse stores it reads correctly).

Why zarr rather than HDF5: a zarr array is a directory of independent files, so worker threads,
processes or machines (Ray, Dask) write disjoint chunks with no lock and no single writer, and an
interrupted write can damage only the chunk being written. HDF5 needs one writer (or MPI-IO) per
file and a process killed during a write can leave the whole file unreadable. Readers (a
PyTorch ``Dataset``) open the arrays lazily and read only the chunks that an index touches.

Layout: work is split into *chunks* of ``chunk_size`` samples (the unit of a task, of resume and
of the completion marker). Each chunk of each array is one zarr *shard* file, written only by the
task of that chunk. Inside a shard, samples are stored in small inner chunks (about 256 KiB) so
that random access, as a shuffled ``DataLoader`` does, decodes little more than it reads (a
single random sample costs about 1 ms; for training, read sorted index batches or load the
arrays into memory, 2.6 GB for the paper's set). Both measurements and coefficients use
Blosc-LZ4 with byte shuffle (about 800 MiB/s on one core): paper-size measurements shrink to
about 80% (the zeros outside the valid pixels). Storing (codec, zarr, fsync) takes about 0.5 s
per 2,000 paper samples, uncompressed or LZ4 alike, against 6 to 9 s of simulation on 2 cores.
Zstd level 3 would reach about 53% for 1.5 to 2.5 times the storing time and slower reads
(``benchmarks/dataset_throughput.py`` measures each codec).

Completion: a chunk task draws, simulates, writes its shard files (zarr writes each through a
temporary file and a rename), fsyncs them, and only then writes its marker atomically
(temporary file, fsync, ``os.replace``, fsync of the directory). The marker of chunk ``k`` is
chunk ``k`` of the ``chunks_done`` array (8 bytes, uncompressed), so the store stays a plain
zarr hierarchy. It holds the store's random ``store_token``, so a straggler from a deleted
store cannot mark a chunk of its replacement, and a missing, empty or foreign marker means "not
done". A full disk, a crash or a ``SIGKILL`` therefore never leaves a marker on a chunk that is
not fully on disk; ``resume`` redoes exactly the chunks without a valid marker. A chunk whose
marker is valid but one of whose files (a shard of ``measurements`` or ``coefficients``, the
chunk of ``sigma``; their keys come from each array's chunk grid and key encoding) is missing or
empty is not done either (issue #27, item 6): :func:`open` refuses the store naming the files,
and ``resume`` redoes the chunk. Every chunk file is written even when it equals the fill value
(``write_empty_chunks=True``), so an absent file is always damage. These are ``stat`` calls; the
bytes inside a file are checked, by the checksum, when they are read.

Distributed use: :func:`create` writes the metadata once; :func:`generate_chunk` ``(path, k)``
is a plain, idempotent function that reads everything else from the store, so an engine can map
it over :func:`missing_chunks` ``(path)``. Locally, :func:`generate` runs the chunks on a thread
pool: ``Simulator.measure_batch`` already uses every core with the GIL released, and two chunks
in flight overlap one chunk's drawing and writing with the other's simulation.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime as _dt
import itertools
import json
import math
import os
import shutil
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._io import atomic_write_bytes, fsync_path, fsync_tree
from .config import Config

__all__ = [
    "DEFAULT_RMS_RANGE",
    "check_highorder",
    "highorder_phase",
    "VAL_FRACTION",
    "Dataset",
    "LazyArray",
    "add_cli",
    "create",
    "generate",
    "generate_chunk",
    "missing_chunks",
    "open",
    "random_coefficients",
    "split_indices",
    "write_recording",
]

FORMAT = "nlwfs.dataset"
FORMAT_VERSION = 1
DEFAULT_RMS_RANGE: tuple[float, float] = (0.003, 5.0)
VAL_FRACTION = 0.2
_ATTR = "nlwfs_dataset"
_DONE = "chunks_done"  # int64 array, one zarr chunk (one file) per chunk: the marker
_ARRAYS = ("measurements", "coefficients", "sigma")
_SPLIT_KEY = (0x5B117,)  # SeedSequence spawn key of the train/validation permutation
_INNER_BYTES = 256 * 1024  # target size of an inner (read) chunk
_MAX_CHUNK_BYTES = 256 * 1024 * 1024  # a chunk's measurements in memory
_MAX_IN_FLIGHT_BYTES = 256 * 1024 * 1024  # all workers' chunks (RSS is about 3x this + 100 MB)
_MAX_SEED = 2**32 - 1  # (seed, i) -> SeedSequence entropy stays one-to-one
_HIGHORDER_KEY = 1  # third SeedSequence word of the high-order screen draws
# New stores end every data array's codec chain with crc32c (issue #27, item 20). A private
# switch so that tests can still make a store as nlwfs made it before (no checksum).
_CHECKSUM = True
_MAX_NAMED = 8  # files or chunks named in one error message


# -- per-sample draws ---------------------------------------------------------------------------
def _check_seed(seed: Any) -> int:
    if (
        isinstance(seed, bool)
        or not isinstance(seed, int | np.integer)
        or not 0 <= seed <= _MAX_SEED
    ):
        raise ValueError(f"`seed` must be an integer in [0, 2**32 - 1], got {seed!r}")
    return int(seed)


def _check_chunk_size(chunk_size: Any) -> int:
    if (
        isinstance(chunk_size, bool)
        or not isinstance(chunk_size, int | np.integer)
        or chunk_size < 1
    ):
        raise ValueError(f"`chunk_size` must be a positive integer, got {chunk_size!r}")
    return int(chunk_size)


def _check_rms_range(rms_range: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in rms_range)
    except (TypeError, ValueError):
        raise ValueError(
            f"`rms_range` must be a pair (low, high) in rad, got {rms_range!r}"
        ) from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"`rms_range` must satisfy 0 < low <= high (finite), got {rms_range!r}")
    return lo, hi


def random_coefficients(
    n_act: int,
    indices: ArrayLike,
    seed: int,
    rms_range: Sequence[float] = DEFAULT_RMS_RANGE,
) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
    """The random DM shapes of samples ``indices``: ``(sigma (K,) float64, coeffs (K, n_act)
    float32)``.

    Sample ``i`` uses its own generator, ``PCG64(SeedSequence([seed, i]))``: first one uniform
    ``u`` gives ``sigma = exp(log(lo) + u (log(hi) - log(lo)))`` (log-uniform on ``rms_range``),
    then ``n_act`` standard normals times ``sigma`` give the coefficients (rad). The result for
    ``i`` does not depend on which other indices are asked for. Training sets
    (:func:`generate`) and evaluation sets draw through this function only.
    """
    if isinstance(n_act, bool) or not isinstance(n_act, int | np.integer) or n_act < 1:
        raise ValueError(f"`n_act` must be a positive integer, got {n_act!r}")
    seed = _check_seed(seed)
    lo, hi = _check_rms_range(rms_range)
    idx = np.asarray(indices)
    if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
        raise ValueError(f"`indices` must be a 1-D integer array, got shape {idx.shape}")
    if idx.size and idx.min() < 0:
        raise ValueError("`indices` must be non-negative")
    log_lo, log_span = math.log(lo), math.log(hi) - math.log(lo)
    sigma = np.empty(idx.size, np.float64)
    coeffs = np.empty((idx.size, int(n_act)), np.float32)
    for k, i in enumerate(idx.tolist()):
        g = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, i])))
        s = math.exp(log_lo + g.random() * log_span)
        sigma[k] = s
        coeffs[k] = g.standard_normal(int(n_act)) * s
    return sigma, coeffs


def split_indices(
    n_samples: int, seed: int, val_fraction: float = VAL_FRACTION
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The deterministic train/validation split: ``(train, val)``, sorted, disjoint, covering
    ``range(n_samples)``, with ``round(val_fraction * n_samples)`` validation samples taken by a
    permutation seeded from ``SeedSequence(seed, spawn_key=...)``, a stream no sample uses."""
    if isinstance(n_samples, bool) or not isinstance(n_samples, int | np.integer) or n_samples < 1:
        raise ValueError(f"`n_samples` must be a positive integer, got {n_samples!r}")
    seed = _check_seed(seed)
    if not 0 <= val_fraction < 1:
        raise ValueError(f"`val_fraction` must be in [0, 1), got {val_fraction!r}")
    n_val = int(round(val_fraction * n_samples))
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=_SPLIT_KEY)))
    perm = rng.permutation(int(n_samples))
    return np.sort(perm[n_val:]).astype(np.int64), np.sort(perm[:n_val]).astype(np.int64)


def check_highorder(highorder: Any) -> dict[str, Any] | None:
    """Validate a ``highorder`` spec: None, or ``{"fraction": f in (0, 1], "r0_range_m": [lo,
    hi]}`` (Fried parameter at ``config.r0_wavelength_m``, drawn log-uniform per sample)."""
    if highorder is None:
        return None
    if not isinstance(highorder, dict):
        raise ValueError(f"`highorder` must be None or a dict, got {type(highorder).__name__}")
    unknown = set(highorder) - {"fraction", "r0_range_m"}
    if unknown:
        raise ValueError(f"`highorder` has unknown keys {sorted(unknown)}")
    try:
        f = float(highorder.get("fraction", 0.5))
        lo, hi = (float(v) for v in highorder.get("r0_range_m", (0.05, 0.5)))
    except (TypeError, ValueError):
        raise ValueError(f"`highorder` must hold numbers, got {highorder!r}") from None
    if not 0 < f <= 1:
        raise ValueError(f"`highorder['fraction']` must be in (0, 1], got {f}")
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"`highorder['r0_range_m']` must satisfy 0 < lo <= hi, got {(lo, hi)}")
    return {"fraction": f, "r0_range_m": [lo, hi]}


def highorder_phase(
    config: Config, indices: ArrayLike, seed: int, highorder: dict[str, Any]
) -> tuple[NDArray[np.float64], NDArray[np.float32]]:
    """The turbulence beyond the DM's reach of samples ``indices``: ``(r0 (K,) float64, phase
    (K, n, n) float32)`` (rad at the sensing wavelength on the pupil grid, 0 outside the pupil
    and for samples without it, which get r0 = 0).

    Sample ``i`` uses ``PCG64(SeedSequence([seed, i, 1]))`` (a stream the coefficients do not
    use): a uniform decides membership (``< fraction``), a second one gives r0 log-uniform in
    ``r0_range_m`` (at ``config.r0_wavelength_m``, scaled by lambda^(6/5)), then ``n^2``
    complex normals make a von Karman screen (outer scale ``config.outer_scale_m``) on the
    ``n x n`` pupil grid, periodic over D (harmless here: the DM-fittable low frequencies, which
    periodicity would distort most, are removed anyway). Every spatial frequency
    with both ``|fx|`` and ``|fy|`` below the DM cut-off ``actuators_across / (2 D)`` is
    removed (the classic fitting-error spectrum), and finally the screen's least-squares
    projection onto the DM's influence functions over the pupil is subtracted, so that what is
    left is exactly what this DM cannot fit: the best DM command for ``DM(c) + screen`` is
    still ``c``, the stored target.
    """
    spec = check_highorder(highorder)
    if spec is None:
        raise ValueError("`highorder` must not be None")
    seed = _check_seed(seed)
    idx = np.asarray(indices)
    n = config.pupil_pixels
    big = n
    dx = config.diameter_m / n
    f = np.fft.fftfreq(big, dx)
    fc = config.actuators_across / (2.0 * config.diameter_m)
    f2 = f[:, None] ** 2 + f[None, :] ** 2 + 1.0 / config.outer_scale_m**2
    shape = f2 ** (-11.0 / 6.0)
    shape[(np.abs(f)[:, None] < fc) & (np.abs(f)[None, :] < fc)] = 0.0
    # sqrt(PSD) df without r0: phase = Re(ifft2(c sqrt(0.023 r0^-5/3 shape) df)) big^2.
    amp = np.sqrt(0.023 * shape) / (big * dx) * big * big
    mask, q = _dm_basis(config)
    lo, hi = spec["r0_range_m"]
    log_lo, log_span = math.log(lo), math.log(hi) - math.log(lo)
    scale = (config.wavelength_m / config.r0_wavelength_m) ** 1.2
    r0s = np.zeros(idx.size, np.float64)
    out = np.zeros((idx.size, n, n), np.float32)
    for k, i in enumerate(idx.tolist()):
        g = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, i, _HIGHORDER_KEY])))
        take, u = g.random(2)
        if take >= spec["fraction"]:
            continue
        r0 = math.exp(log_lo + u * log_span)
        r0s[k] = r0
        c = g.standard_normal((big, big)) + 1j * g.standard_normal((big, big))
        ph = np.fft.ifft2(c * amp).real * (r0 * scale) ** (-5.0 / 6.0)
        out[k] = ph
    # Remove what the DM (and piston) can fit, for all samples at once (BLAS-3).
    sel = np.flatnonzero(r0s > 0)
    if sel.size:
        v = out[sel][:, mask].astype(np.float64)
        v -= (v @ q) @ q.T
        w = np.zeros((sel.size, n, n), np.float32)
        w[:, mask] = v
        out[sel] = w
    return r0s, out


_basis_cache: dict[str, tuple[NDArray[np.bool_], NDArray[np.float64]]] = {}
_basis_lock = threading.Lock()


def _dm_basis(config: Config) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """The pupil mask ``(n, n)`` and an orthonormal basis ``(n_pupil_pixels, rank)`` of the
    DM's influence functions (and piston) over it, cached per sensor configuration."""
    key = config.sensor_hash()
    with _basis_lock:
        hit = _basis_cache.get(key)
        if hit is None:
            from .simulator import Simulator

            sim = Simulator(config)
            mask = sim.pupil_mask
            na = sim.num_actuators
            f = np.empty((int(mask.sum()), na + 1))
            for i in range(na):
                e = np.zeros(na)
                e[i] = 1.0
                f[:, i] = sim.dm_phase(e)[mask]
            f[:, na] = 1.0
            # Q = F V L^-1/2 from the eigendecomposition F^T F = V L V^T (cheaper than an SVD).
            lam, vec = np.linalg.eigh(f.T @ f)
            keep = lam > 1e-10 * lam[-1]
            q = np.ascontiguousarray((f @ vec[:, keep]) / np.sqrt(lam[keep]))
            hit = (mask, q)
            _basis_cache.clear()
            _basis_cache[key] = hit
        return hit


# -- store metadata -----------------------------------------------------------------------------
def _read_meta(path: Path) -> dict[str, Any] | None:
    """The dataset attributes of the store at ``path``, or None if it is not an nlwfs dataset."""
    try:
        with (path / "zarr.json").open("rb") as f:
            doc = json.load(f)
    except (OSError, ValueError):
        return None
    attrs = doc.get("attributes") if isinstance(doc, dict) else None
    meta = attrs.get(_ATTR) if isinstance(attrs, dict) else None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        return None
    return meta


def _damaged_root(path: Path) -> str | None:
    """Why the store at ``path`` looks like an nlwfs dataset whose root ``zarr.json`` is damaged
    (truncated, not JSON, not an object), or None. It must hold the dataset's own folders
    (``measurements``, ``coefficients``, ``sigma``, ``chunks_done``), so that a damaged store can
    be replaced with ``overwrite`` while any other folder is still never deleted."""
    root = path / "zarr.json"
    if not root.is_file() or not all((path / n).is_dir() for n in (*_ARRAYS, _DONE)):
        return None
    try:
        with root.open("rb") as f:
            doc = json.load(f)
    except ValueError as e:
        return f"its zarr.json cannot be parsed ({e}; truncated or overwritten?)"
    except OSError as e:
        return f"its zarr.json cannot be read ({e})"
    if not isinstance(doc, dict):
        return "its zarr.json is not a JSON object"
    return None


def _existing_store(path: Path) -> dict[str, Any] | None:
    """The metadata of the nlwfs dataset at ``path`` (which exists and is not empty), or None
    for one whose root ``zarr.json`` is damaged; anything else is a ``FileExistsError``: it is
    never written into or deleted."""
    meta = _read_meta(path)
    if meta is None and _damaged_root(path) is None:
        raise FileExistsError(
            f"{str(path)!r} exists and is not an nlwfs dataset; refusing to write into or delete "
            "it (choose another path or remove it yourself)"
        )
    return meta


def _meta_or_raise(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise FileNotFoundError(f"no dataset at {str(path)!r}")
    meta = _read_meta(path)
    if meta is None and (why := _damaged_root(path)) is not None:
        raise ValueError(
            f"dataset {str(path)!r} is damaged: {why}; regenerate it (nlwfs dataset generate ... "
            "--overwrite)"
        )
    if meta is None:
        raise ValueError(f"{str(path)!r} is not an nlwfs dataset (no {_ATTR!r} in zarr.json)")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"dataset {str(path)!r} has format version {meta.get('format_version')}, this nlwfs "
            f"reads version {FORMAT_VERSION}; regenerate it with --overwrite"
        )
    _check_meta(path, meta)
    return meta


def _check_meta(path: Path, meta: dict[str, Any]) -> None:
    """Refuse damaged metadata by name (issue #27, items 11 and 21): a missing or mistyped
    entry, or a chunk count that does not follow from the sample count and chunk size (a
    corrupted ``num_chunks = 10**9`` made ``open`` run for hours)."""

    def bad(key: str, why: str) -> ValueError:
        return ValueError(f"dataset {str(path)!r}: metadata {key!r} {why}; the store is damaged")

    for key in ("store_token", "n_samples", "chunk_size", "num_chunks", "n_train", "n_val"):
        v = meta.get(key)
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad(key, "is missing" if v is None else f"must be an integer, got {v!r}")
    for key in ("config", "config_hash"):
        if not isinstance(meta.get(key), str):
            raise bad(key, "is missing" if meta.get(key) is None else "must be a string")
    n, cs = meta["n_samples"], meta["chunk_size"]
    if n < 1 or cs < 1:
        raise bad("n_samples" if n < 1 else "chunk_size", "must be positive")
    if meta["num_chunks"] != -(-n // cs):
        raise bad(
            "num_chunks",
            f"is {meta['num_chunks']}, but {n} samples in chunks of {cs} make {-(-n // cs)}",
        )
    if meta["n_train"] < 0 or meta["n_val"] < 0 or meta["n_train"] + meta["n_val"] != n:
        raise bad("n_train", f"+ n_val must be n_samples ({n})")


def _auto_chunk_size(config: Config) -> int:
    """Samples per chunk: about 16 MiB of measurements, a power of two in [64, 4096]."""
    per_sample = 2 * config.output_pixels**2 * 4
    n = max(1, (16 * 1024 * 1024) // per_sample)
    return int(min(4096, max(64, 2 ** int(math.log2(n)))))


def _inner(chunk_size: int, bytes_per_sample: int) -> int:
    """The largest divisor of ``chunk_size`` whose inner chunk stays under ``_INNER_BYTES``."""
    target = max(1, _INNER_BYTES // bytes_per_sample)
    for d in range(min(target, chunk_size), 0, -1):
        if chunk_size % d == 0:
            return d
    return 1


def _identity(meta: dict[str, Any]) -> dict[str, Any]:
    """What must agree for a store to be resumed."""
    keys = (
        "format_version",
        "config_hash",
        "seed",
        "rms_range",
        "n_samples",
        "chunk_size",
        "highorder",
    )
    return {k: meta.get(k) for k in keys} | {"nlwfs_version": meta.get("nlwfs_version")}


def _num_actuators(config: Config) -> int:
    from .simulator import Simulator

    return Simulator(config).num_actuators


def create(
    config: Config,
    n_samples: int,
    path: str | os.PathLike[str],
    seed: int = 0,
    rms_range: Sequence[float] = DEFAULT_RMS_RANGE,
    chunk_size: int | None = None,
    highorder: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Create an empty dataset store at ``path`` (which must not exist, or be an empty
    directory) and return its metadata. The store is built beside ``path`` and renamed into
    place, so ``path`` is either absent or a complete store. :func:`generate` calls this."""
    return _create(config, n_samples, path, seed, rms_range, chunk_size, highorder)


def _create(
    config: Config,
    n_samples: int,
    path: str | os.PathLike[str],
    seed: int = 0,
    rms_range: Sequence[float] = DEFAULT_RMS_RANGE,
    chunk_size: int | None = None,
    highorder: dict[str, Any] | None = None,
    source: dict[str, Any] | None = None,
    split: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None,
) -> dict[str, Any]:
    """:func:`create`, also for recorded samples (:func:`write_recording`): ``source``
    describes where they came from (None: drawn here, see the module doc) and ``split`` gives
    the (train, val) indices (None: the seeded per-sample split)."""
    import zarr
    from zarr.codecs import BloscCodec, Crc32cCodec

    from . import __version__

    if not isinstance(config, Config):
        raise ValueError(f"`config` must be an nlwfs.Config, got {type(config).__name__}")
    if isinstance(n_samples, bool) or not isinstance(n_samples, int | np.integer) or n_samples < 1:
        raise ValueError(f"`n_samples` must be a positive integer, got {n_samples!r}")
    n_samples = int(n_samples)
    seed = _check_seed(seed)
    lo, hi = _check_rms_range(rms_range)
    highorder = check_highorder(highorder)
    m = config.output_pixels
    map_bytes = 2 * m * m * 4
    chunk_size = _auto_chunk_size(config) if chunk_size is None else _check_chunk_size(chunk_size)
    if chunk_size * map_bytes > _MAX_CHUNK_BYTES:
        raise ValueError(
            f"`chunk_size` {chunk_size} holds {chunk_size * map_bytes / 2**20:.0f} MiB of "
            f"measurements; the limit is {_MAX_CHUNK_BYTES // 2**20} MiB "
            f"(at most {_MAX_CHUNK_BYTES // map_bytes} samples for this config)"
        )
    n_act = _num_actuators(config)
    train, val = split_indices(n_samples, seed) if split is None else split
    meta: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config.to_json(),
        "config_hash": config.hash(),
        "sensor_hash": config.sensor_hash(),
        "seed": seed,
        "rms_range": [lo, hi],
        "highorder": highorder,
        "n_samples": n_samples,
        "chunk_size": chunk_size,
        "num_chunks": -(-n_samples // chunk_size),
        "num_actuators": n_act,
        "photons": config.photons,
        "val_fraction": VAL_FRACTION,
        "n_train": int(train.size),
        "n_val": int(val.size),
        "nlwfs_version": __version__,
        "store_token": int.from_bytes(os.urandom(8), "little") >> 1 | 1,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "sampling": (
            "sample i: PCG64(SeedSequence([seed, i])): u = random(); sigma = exp(log lo + u "
            "(log hi - log lo)); coefficients = sigma * standard_normal(num_actuators) as "
            "float32; measurements = Simulator.measure_batch(coefficients, photons, seed, "
            "first_index=i" + (", extra_phase=highorder_phase(...))" if highorder else ")")
        ),
    }
    if source is not None:
        meta["source"] = source
        meta["sampling"] = str(source.get("sampling", "recorded"))
    path = Path(path)
    if path.exists() and not (path.is_dir() and not any(path.iterdir())):
        raise FileExistsError(f"{str(path)!r} already exists")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.creating-{uuid.uuid4().hex[:8]}")
    try:
        group = zarr.open_group(tmp, mode="w-", zarr_format=3)
        group.attrs[_ATTR] = meta
        codec = BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")
        # The checksum goes last, over the compressed bytes: inside a shard each inner chunk
        # carries its own crc32c (zarr already checksums the shard index).
        crc: tuple[Any, ...] = (Crc32cCodec(),) if _CHECKSUM else ()
        key_enc = {"name": "default", "separator": "/"}
        for name, shape, dtype in (
            ("measurements", (n_samples, 2, m, m), "float32"),
            ("coefficients", (n_samples, n_act), "float32"),
        ):
            per_sample = int(np.prod(shape[1:])) * 4
            inner = _inner(chunk_size, per_sample)
            group.create_array(
                name,
                shape=shape,
                dtype=dtype,
                chunks=(inner, *shape[1:]),
                shards=(chunk_size, *shape[1:]),
                compressors=(codec, *crc),
                fill_value=0.0,
                chunk_key_encoding=key_enc,
            )
        group.create_array(
            "sigma",
            shape=(n_samples,),
            dtype="float64",
            chunks=(chunk_size,),
            compressors=crc or None,
            fill_value=0.0,
            chunk_key_encoding=key_enc,
        )
        for name, idx in (("train_indices", train), ("val_indices", val)):
            a = group.create_array(
                name,
                shape=idx.shape,
                dtype="int64",
                chunks=(max(1, idx.size),),
                compressors=(codec, *crc),
                fill_value=0,
                chunk_key_encoding=key_enc,
            )
            if idx.size:
                a[:] = idx
        # The markers stay 8 raw bytes without a checksum: each holds the random store token,
        # so a damaged marker reads as "not done" and its chunk is redone, never trusted.
        group.create_array(
            _DONE,
            shape=(meta["num_chunks"],),
            dtype="<i8",
            chunks=(1,),
            compressors=None,
            fill_value=0,
            chunk_key_encoding=key_enc,
        )
        fsync_tree(tmp)
        os.replace(tmp, path)  # also replaces an empty directory
        fsync_path(path.parent)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return meta


# -- chunk tasks --------------------------------------------------------------------------------
def _marker(path: Path, k: int) -> Path:
    return path / _DONE / "c" / str(k)


def _marker_ok(path: Path, k: int, token: int) -> bool:
    try:
        b = _marker(path, k).read_bytes()
    except OSError:
        return False
    return len(b) == 8 and int.from_bytes(b, "little") == token


def _layouts(path: Path) -> list[tuple[str, Any]]:
    """``(name, zarr array metadata)`` of the per-sample arrays (``_ARRAYS``) of a store."""
    import zarr

    out = []
    for name in _ARRAYS:
        try:
            md = zarr.open_array(path / name, mode="r").metadata
        except Exception as e:  # a missing or unreadable zarr.json: nothing to resume from
            raise ValueError(
                f"dataset {str(path)!r}: array {name!r} cannot be opened ({e}); the store is "
                "damaged, regenerate it (nlwfs dataset generate ... --overwrite)"
            ) from e
        out.append((name, md))
    return out


def _outer_keys(md: Any, lo: int, hi: int) -> list[str]:
    """The store keys (``c/9/0/0/0``) of the outer chunks (shards, or chunks of an unsharded
    array) holding samples ``lo`` to ``hi - 1`` of an array, from its chunk grid and chunk key
    encoding."""
    grid = tuple(md.chunk_grid.chunk_shape)
    ranges = [range(lo // grid[0], (hi - 1) // grid[0] + 1)] if hi > lo else [range(0)]
    ranges += [range(-(-s // c)) for s, c in zip(md.shape[1:], grid[1:], strict=True)]
    return [md.encode_chunk_key(coords) for coords in itertools.product(*ranges)]


def _lost_files(path: Path, meta: dict[str, Any], chunks: Iterable[int]) -> dict[int, list[str]]:
    """The chunk files (``measurements/c/9/0/0/0``, relative to ``path``) of ``chunks`` that
    are missing or empty, by chunk; chunks whose files are all there are left out.

    Every chunk file is always written: :func:`_write_chunk_data` writes with
    ``write_empty_chunks=True`` (as it always did), so even a chunk equal to the fill value has
    its file, and an absent one is damage, never an "empty chunk" zarr skipped. An empty file
    is damage too (zarr reads a zero-length shard as fill values). Only ``stat`` calls: the
    data is not read."""
    chunks = list(chunks)
    if not chunks:
        return {}
    layouts = _layouts(path)
    cs, n = meta["chunk_size"], meta["n_samples"]
    lost: dict[int, list[str]] = {}
    for k in chunks:
        lo, hi = k * cs, min(n, (k + 1) * cs)
        for name, md in layouts:
            for key in _outer_keys(md, lo, hi):
                try:
                    ok = (path / name / key).stat().st_size > 0
                except OSError:
                    ok = False
                if not ok:
                    lost.setdefault(k, []).append(f"{name}/{key}")
    return lost


def _chunk_state(path: Path, meta: dict[str, Any]) -> tuple[list[int], dict[int, list[str]]]:
    """``(missing, lost)``: the chunks that are not done (no valid marker, or a marker but
    missing chunk files), and among them those with a marker, with their missing files."""
    token = meta["store_token"]
    marked = [k for k in range(meta["num_chunks"]) if _marker_ok(path, k, token)]
    lost = _lost_files(path, meta, marked)
    done = set(marked) - set(lost)
    return [k for k in range(meta["num_chunks"]) if k not in done], lost


def missing_chunks(path: str | os.PathLike[str]) -> list[int]:
    """Indices of the chunks of the store at ``path`` that are not complete: no valid
    completion marker, or a marker while one of the chunk's files is missing or empty (a shard
    deleted by hand, a lost file). :func:`generate_chunk` (and so ``resume``) redoes them."""
    p = Path(path)
    return _chunk_state(p, _meta_or_raise(p))[0]


_sim_cache: dict[str, Any] = {}
_sim_lock = threading.Lock()


def _simulator(config_json: str) -> Any:
    from .simulator import Simulator

    with _sim_lock:
        sim = _sim_cache.get(config_json)
        if sim is None:
            sim = Simulator(Config.from_json(config_json))
            _sim_cache.clear()
            _sim_cache[config_json] = sim
        return sim


def _write_chunk_data(path: Path, start: int, sigma: Any, coeffs: Any, meas: Any) -> None:
    import zarr

    for name, data in (("sigma", sigma), ("coefficients", coeffs), ("measurements", meas)):
        # write_empty_chunks: every chunk gets its file, even one equal to the fill value, so
        # that a missing file always means damage (see _lost_files).
        arr = zarr.open_array(path / name, mode="r+").with_config({"write_empty_chunks": True})
        arr[start : start + len(data)] = data


def generate_chunk(path: str | os.PathLike[str], chunk_index: int, force: bool = False) -> int:
    """Compute and write chunk ``chunk_index`` of the store at ``path``; return the number of
    samples written (0 when the chunk was already complete and ``force`` is false).

    Everything (config, seed, sizes) comes from the store, so this is a plain idempotent task
    for any executor: running it twice, or concurrently with itself, writes the same bytes."""
    p = Path(path)
    meta = _meta_or_raise(p)
    n_chunks = meta["num_chunks"]
    if isinstance(chunk_index, bool) or not isinstance(chunk_index, int | np.integer):
        raise ValueError(f"`chunk_index` must be an integer, got {chunk_index!r}")
    k = int(chunk_index)
    if not 0 <= k < n_chunks:
        raise ValueError(f"`chunk_index` {k} is out of range: the store has {n_chunks} chunks")
    token = meta["store_token"]
    marker = _marker(p, k)
    if _marker_ok(p, k, token):
        if not force and not _lost_files(p, meta, [k]):
            return 0
        # Redo it (forced, or a chunk file is missing): no marker while the files change.
        marker.unlink(missing_ok=True)
        fsync_path(marker.parent)
    if meta.get("source") is not None:
        raise ValueError(
            f"dataset {str(p)!r} holds recorded samples ({meta['source'].get('kind')!r}); chunk "
            f"{k} cannot be regenerated: record it again (write_recording(..., overwrite=True))"
        )
    cs, n = meta["chunk_size"], meta["n_samples"]
    start, stop = k * cs, min(n, (k + 1) * cs)
    sim = _simulator(meta["config"])
    if sim.num_actuators != meta["num_actuators"]:
        raise ValueError(
            f"this nlwfs build gives {sim.num_actuators} actuators for the stored config, the "
            f"store was made with {meta['num_actuators']}"
        )
    sigma, coeffs = random_coefficients(
        sim.num_actuators, np.arange(start, stop), meta["seed"], meta["rms_range"]
    )
    extra = None
    if meta.get("highorder"):
        _, extra = highorder_phase(
            sim.config, np.arange(start, stop), meta["seed"], meta["highorder"]
        )
    meas = sim.measure_batch(
        coeffs, photons=meta["photons"], seed=meta["seed"], first_index=start, extra_phase=extra
    )
    _commit_chunk(p, k, token, start, sigma, coeffs, meas)
    return stop - start


def _commit_chunk(
    p: Path, k: int, token: int, start: int, sigma: Any, coeffs: Any, meas: Any
) -> None:
    """Write chunk ``k``'s data, fsync it, then its completion marker (atomically)."""
    marker = _marker(p, k)
    _write_chunk_data(p, start, sigma, coeffs, meas)
    for name in _ARRAYS:  # the chunk's shard files (or chunk file, for sigma) and their dirs
        fsync_tree(p / name / "c" / str(k))
        fsync_path(p / name / "c")
        fsync_path(p / name)
    # The marker: zarr chunk k of `chunks_done` (bytes codec, little-endian int64, 8 bytes).
    atomic_write_bytes(marker, int(token).to_bytes(8, "little"))
    fsync_path(marker.parent)
    fsync_path(marker.parent.parent)


# -- generation driver --------------------------------------------------------------------------
def _prepare(
    config: Config,
    n_samples: int,
    path: Path,
    seed: int,
    rms_range: Sequence[float],
    chunk_size: int | None,
    resume: bool,
    overwrite: bool,
    highorder: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Create the store, or check that the existing one may be resumed; return its metadata."""
    if resume and overwrite:
        raise ValueError(
            "resume and overwrite exclude each other: resume finishes the store made with the "
            "same settings, overwrite replaces it (pass one)"
        )
    if not path.exists() or (path.is_dir() and not any(path.iterdir())):
        return create(config, n_samples, path, seed, rms_range, chunk_size, highorder)
    meta = _existing_store(path)
    if meta is None and not overwrite:
        raise ValueError(
            f"dataset {str(path)!r} is damaged: {_damaged_root(path)}; nothing can be resumed "
            "from it, pass overwrite=True (--overwrite) to replace it"
        )
    if overwrite:
        shutil.rmtree(path)
        return create(config, n_samples, path, seed, rms_range, chunk_size, highorder)
    from . import __version__

    wanted = {
        "format_version": FORMAT_VERSION,
        "config_hash": config.hash(),
        "seed": _check_seed(seed),
        "rms_range": list(_check_rms_range(rms_range)),
        "n_samples": n_samples,
        "chunk_size": meta.get("chunk_size") if chunk_size is None else chunk_size,
        "highorder": check_highorder(highorder),
        "nlwfs_version": __version__,
    }
    have = _identity(meta)
    diffs = [
        f"{k}: store has {have[k]!r}, requested {wanted[k]!r}"
        for k in wanted
        if have[k] != wanted[k]
    ]
    if diffs:
        raise ValueError(
            f"dataset {str(path)!r} was made with different settings ("
            + "; ".join(diffs)
            + "); pass overwrite=True (--overwrite) to replace it, or use another path"
        )
    if not resume:
        done = meta["num_chunks"] - len(missing_chunks(path))
        raise FileExistsError(
            f"dataset {str(path)!r} already exists ({done} of {meta['num_chunks']} chunks "
            "complete); pass resume=True (--resume) to finish it or overwrite=True (--overwrite) "
            "to replace it"
        )
    # Temporary files of writes that were killed (zarr writes `<key>.<hex>.partial`, then
    # renames). Resuming means the earlier run is over, so they belong to no live writer.
    for name in _ARRAYS:
        for tmp in (path / name).rglob("*.partial"):
            tmp.unlink(missing_ok=True)
    for tmp in (path / _DONE / "c").glob(".*.tmp"):
        tmp.unlink(missing_ok=True)
    return meta


def generate(
    config: Config,
    n_samples: int,
    path: str | os.PathLike[str],
    seed: int = 0,
    rms_range: Sequence[float] = DEFAULT_RMS_RANGE,
    workers: int | None = None,
    chunk_size: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    executor: str = "thread",
    highorder: dict[str, Any] | None = None,
) -> Dataset:
    """Generate ``n_samples`` (coefficients, measurement) pairs of ``config`` into the zarr store
    at ``path`` and return it opened (:func:`open`).

    ``workers``: chunks in flight (default 2; each ``measure_batch`` already uses every core).
    ``executor``: ``"thread"`` (default) or ``"process"`` (one process per worker).
    ``chunk_size``: samples per chunk (default: about 16 MiB of measurements).
    ``resume``: finish an interrupted store made with the same settings, redoing only the chunks
    without a completion marker. ``overwrite``: replace an existing nlwfs dataset. An existing
    store with other settings (config, seed, size, ...) is refused without ``overwrite``.
    Memory: about ``workers x 3 x`` one chunk's measurements (``progress`` shows a tqdm bar).
    ``highorder``: ``{"fraction": f, "r0_range_m": [lo, hi]}`` adds turbulence beyond the DM's
    reach to a fraction f of the samples (:func:`highorder_phase`); None (default) is the
    paper's set.
    """
    return _generate(
        config,
        n_samples,
        path,
        seed,
        rms_range,
        workers,
        chunk_size,
        resume,
        overwrite,
        progress,
        executor,
        highorder,
    )[0]


def _generate(
    config: Config,
    n_samples: int,
    path: str | os.PathLike[str],
    seed: int,
    rms_range: Sequence[float],
    workers: int | None,
    chunk_size: int | None,
    resume: bool,
    overwrite: bool,
    progress: bool,
    executor: str,
    highorder: dict[str, Any] | None = None,
) -> tuple[Dataset, int]:
    """:func:`generate`, also returning the number of samples simulated by this call."""
    if not isinstance(config, Config):
        raise ValueError(f"`config` must be an nlwfs.Config, got {type(config).__name__}")
    if isinstance(n_samples, bool) or not isinstance(n_samples, int | np.integer) or n_samples < 1:
        raise ValueError(f"`n_samples` must be a positive integer, got {n_samples!r}")
    if workers is None:
        workers = 2
    if (
        isinstance(workers, bool)
        or not isinstance(workers, int | np.integer)
        or not 1 <= workers <= 64
    ):
        raise ValueError(f"`workers` must be an integer in [1, 64], got {workers!r}")
    if executor not in ("thread", "process"):
        raise ValueError(f"`executor` must be 'thread' or 'process', got {executor!r}")
    p = Path(path)
    if chunk_size is not None:
        chunk_size = _check_chunk_size(chunk_size)
    cs = chunk_size or (_read_meta(p) or {}).get("chunk_size") or _auto_chunk_size(config)
    in_flight = min(int(workers), -(-int(n_samples) // cs)) * cs * 2 * config.output_pixels**2 * 4
    if in_flight > _MAX_IN_FLIGHT_BYTES:
        raise ValueError(
            f"{workers} workers x chunks of {cs} samples would keep {in_flight / 2**20:.0f} MiB "
            f"of measurements in flight (limit {_MAX_IN_FLIGHT_BYTES // 2**20} MiB, to bound "
            "memory); use fewer workers or a smaller chunk_size"
        )
    meta = _prepare(
        config, int(n_samples), p, seed, rms_range, chunk_size, resume, overwrite, highorder
    )
    todo = missing_chunks(p)
    cs, n = meta["chunk_size"], meta["n_samples"]
    sizes = {k: min(n, (k + 1) * cs) - k * cs for k in todo}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(
            total=n,
            initial=n - sum(sizes.values()),
            unit="sample",
            desc=f"dataset {p.name}",
            dynamic_ncols=True,
            smoothing=0.1,
        )
    try:
        _run_chunks(
            p, todo, int(workers), executor, lambda k: bar.update(sizes[k]) if bar else None
        )
    finally:
        if bar is not None:
            bar.close()
    return open(p), sum(sizes.values())


def _process_init() -> None:
    # One rayon thread per process: the pool, not rayon, spreads the work over the cores.
    os.environ.setdefault("RAYON_NUM_THREADS", "1")


def _run_chunks(
    path: Path, todo: Iterable[int], workers: int, executor: str, done: Callable[[int], Any]
) -> None:
    todo = list(todo)
    if not todo:
        return
    if workers == 1 and executor == "thread":
        for k in todo:
            generate_chunk(path, k)
            done(k)
        return
    if executor == "process":
        import multiprocessing as mp

        pool: cf.Executor = cf.ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=_process_init
        )
    else:
        pool = cf.ThreadPoolExecutor(workers, thread_name_prefix="nlwfs-dataset")
    with pool:
        # Keep at most `workers` chunks submitted, so memory stays bounded for any N.
        pending: dict[cf.Future[int], int] = {}
        it = iter(todo)
        try:
            for k in it:
                pending[pool.submit(generate_chunk, str(path), k)] = k
                if len(pending) >= workers:
                    break
            while pending:
                finished, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for f in finished:
                    k = pending.pop(f)
                    f.result()
                    done(k)
                    nxt = next(it, None)
                    if nxt is not None:
                        pending[pool.submit(generate_chunk, str(path), nxt)] = nxt
        except BaseException:
            for f in pending:
                f.cancel()
            raise


# -- reading ------------------------------------------------------------------------------------
class LazyArray:
    """A read-only view of one stored array: ``a[i]``, ``a[start:stop:step]``, ``a[index_array]``
    or ``a[bool_mask]`` read only the chunks involved and return numpy arrays. It pickles by
    path, so it can go to ``DataLoader`` worker processes.

    A chunk whose bytes fail to decode (its crc32c checksum does not match, in stores made
    since issue #27 item 20; or its compressed data is broken, in older ones) raises
    ``ValueError`` naming the array, the chunk, its samples and its file."""

    def __init__(self, path: Path, name: str) -> None:
        self._path, self._name = path, name
        self._arr: Any = None
        a = self._zarr
        self.shape: tuple[int, ...] = tuple(a.shape)
        self.dtype = np.dtype(a.dtype)

    @property
    def _zarr(self) -> Any:
        if self._arr is None:
            import zarr

            self._arr = zarr.open_array(self._path / self._name, mode="r")
        return self._arr

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_arr": None}

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __repr__(self) -> str:
        return f"LazyArray({self._name!r}, shape={self.shape}, dtype={self.dtype})"

    def __array__(self, dtype: Any = None, copy: Any = None) -> NDArray[Any]:
        a = self[:]
        return a if dtype is None else a.astype(dtype, copy=False)

    def _read(self, fetch: Callable[[], Any], rows: Callable[[], NDArray[np.int64]]) -> Any:
        """``np.asarray(fetch())``; a decoding error becomes a ValueError naming the damaged
        chunks among those holding ``rows()`` (the sample indices read)."""
        try:
            return np.asarray(fetch())
        except (ValueError, RuntimeError) as e:  # crc32c mismatch; broken blosc data
            damage = self._damage(rows())
            if damage is None:
                raise
            raise damage from e

    def _damage(self, rows: NDArray[np.int64]) -> ValueError | None:
        """Read each outer chunk holding ``rows`` alone; the error naming those that fail to
        decode, or None when all decode (the error was not damage)."""
        a = self._zarr
        c0 = int(a.metadata.chunk_grid.chunk_shape[0])
        n = self.shape[0]
        bad: list[tuple[int, int, int, list[str], str]] = []
        for j in np.unique(rows // c0).tolist():
            lo, hi = j * c0, min(n, (j + 1) * c0)
            try:
                a[lo:hi]
            except (ValueError, RuntimeError) as e:
                keys = [f"{self._name}/{k}" for k in _outer_keys(a.metadata, lo, hi)]
                bad.append((j, lo, hi, keys, str(e)))
        if not bad:
            return None
        where = "; ".join(
            f"chunk {j} (samples {lo} to {hi - 1}, file {', '.join(keys)}) fails to decode: {why}"
            for j, lo, hi, keys, why in bad[:_MAX_NAMED]
        )
        if len(bad) > _MAX_NAMED:
            where += f"; and {len(bad) - _MAX_NAMED} more chunks"
        if self._name in _ARRAYS:
            meta = _read_meta(self._path) or {}
            cs = meta.get("chunk_size") or c0
            markers = sorted({f"{_DONE}/c/{lo // cs}" for _, lo, _, _, _ in bad})
            fix = (
                "delete the damaged file(s) (or the chunk marker(s) "
                + ", ".join(markers[:_MAX_NAMED])
                + ") and resume generation (nlwfs dataset generate ... --resume), which redoes "
                "exactly those chunks, or regenerate the store with --overwrite"
            )
        else:
            fix = "regenerate the store (nlwfs dataset generate ... --overwrite)"
        return ValueError(
            f"dataset {str(self._path)!r}: array {self._name!r}, {where}; the store is "
            f"damaged: {fix}"
        )

    def __getitem__(self, key: Any) -> Any:
        if not isinstance(key, tuple):
            key = (key,)
        first, rest = (key[0], key[1:]) if key else (slice(None), ())
        n = self.shape[0] if self.shape else 0
        if isinstance(first, slice) or first is Ellipsis:
            sl = first if isinstance(first, slice) else slice(None)
            return self._read(
                lambda: self._zarr[key], lambda: np.arange(*sl.indices(n), dtype=np.int64)
            )
        if isinstance(first, int | np.integer) and not isinstance(first, bool):
            i = int(first)
            if not -n <= i < n:
                raise IndexError(f"index {i} is out of bounds for length {n}")
            return self._read(
                lambda: self._zarr[(i % n, *rest)], lambda: np.array([i % n], np.int64)
            )
        idx = np.asarray(first)
        n = self.shape[0]
        if idx.dtype == bool:
            if idx.shape != (n,):
                raise IndexError(f"boolean index must have shape ({n},), got {idx.shape}")
            idx = np.flatnonzero(idx)
        if idx.dtype.kind not in "iu" or idx.ndim != 1:
            raise IndexError(f"unsupported index {first!r}: use an int, a slice or a 1-D array")
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"index out of bounds for length {n}")
        idx = idx % n if idx.size else idx.astype(np.int64)
        uniq, inverse = np.unique(idx, return_inverse=True)
        if uniq.size == 0:
            out = np.empty((0, *self.shape[1:]), self.dtype)
        else:
            out = self._read(lambda: self._zarr.oindex[(uniq,)], lambda: uniq.astype(np.int64))
        out = out[inverse]
        return out[(slice(None), *rest)] if rest else out


class Dataset:
    """An opened dataset store (see :func:`open`).

    ``measurements`` ``(N, 2, m, m)`` float32, ``coefficients`` ``(N, M)`` float32 and ``sigma``
    ``(N,)`` float64 are :class:`LazyArray` views; ``train_indices`` / ``val_indices`` are numpy
    arrays; ``metadata`` is the stored dict (``"config"`` JSON, ``"config_hash"``, ``"seed"``,
    ``"nlwfs_version"``, ``"rms_range"``, ...); ``config`` the :class:`~nlwfs.Config`.
    ``ds[idx]`` is ``(measurements[idx], coefficients[idx])``, so the object serves as a
    map-style PyTorch dataset (wrap it in ``torch.utils.data.Subset(ds, ds.train_indices)``).
    """

    def __init__(self, path: Path, meta: dict[str, Any], missing: list[int]) -> None:
        self.path = path
        self.metadata = meta
        self.config = Config.from_json(meta["config"])
        self.missing_chunks = missing
        self.measurements = LazyArray(path, "measurements")
        self.coefficients = LazyArray(path, "coefficients")
        self.sigma = LazyArray(path, "sigma")
        self.train_indices = LazyArray(path, "train_indices")[:]
        self.val_indices = LazyArray(path, "val_indices")[:]

    @property
    def complete(self) -> bool:
        return not self.missing_chunks

    @property
    def config_hash(self) -> str:
        return str(self.metadata["config_hash"])

    def __len__(self) -> int:
        return int(self.metadata["n_samples"])

    def __getitem__(self, idx: Any) -> tuple[Any, Any]:
        return self.measurements[idx], self.coefficients[idx]

    def __repr__(self) -> str:
        md = self.metadata
        state = "complete" if self.complete else f"{len(self.missing_chunks)} chunks missing"
        return (
            f"Dataset({str(self.path)!r}: {len(self)} samples ({md['n_train']} train, "
            f"{md['n_val']} val), config {self.config.name!r} {md['config_hash']}, seed "
            f"{md['seed']}, {state})"
        )


def _lost_message(path: Path, lost: dict[int, list[str]]) -> str:
    files = [f for k in sorted(lost) for f in lost[k]]
    named = ", ".join(files[:_MAX_NAMED])
    if len(files) > _MAX_NAMED:
        named += f" and {len(files) - _MAX_NAMED} more"
    chunks = ", ".join(map(str, sorted(lost)[:_MAX_NAMED])) + (
        ", ..." if len(lost) > _MAX_NAMED else ""
    )
    return (
        f"dataset {str(path)!r} is damaged: {len(lost)} chunk(s) marked complete ({chunks}) "
        f"have missing or empty files: {named} (they would read as zeros); regenerate them "
        "with resume=True (nlwfs dataset generate ... --resume)"
    )


def open(path: str | os.PathLike[str], allow_incomplete: bool = False) -> Dataset:
    """Open a dataset store for reading. An unfinished store (chunks without a completion
    marker, whose values would read as zeros) raises ``ValueError`` unless
    ``allow_incomplete``; so does a store whose markers say complete but where a chunk's file
    is missing or empty (a deleted shard), naming the files (checked by ``stat``, without
    reading data). Both are repaired by ``resume=True``. Damaged bytes inside a file are found
    when it is read (:class:`LazyArray`)."""
    p = Path(path)
    meta = _meta_or_raise(p)
    missing, lost = _chunk_state(p, meta)
    if missing and not allow_incomplete:
        if lost:
            other = len(missing) - len(lost)
            raise ValueError(
                _lost_message(p, lost)
                + (f"; {other} more chunks are not generated yet" if other else "")
            )
        raise ValueError(
            f"dataset {str(p)!r} is incomplete: {len(missing)} of {meta['num_chunks']} chunks "
            "missing; finish it with resume=True (nlwfs dataset generate ... --resume) or pass "
            "allow_incomplete=True"
        )
    return Dataset(p, meta, missing)


# -- recorded samples -----------------------------------------------------------------------------
def _concatenate(
    parts: list[Any], config: Config | None
) -> tuple[Any, list[dict[str, Any]], NDArray[np.int64]]:
    """One LoopRecording of several (same sensor; runs renumbered apart, in order), each part's
    conditions, and the part of every frame."""
    import dataclasses

    first = parts[0]
    for r in parts[1:]:
        if r.config.sensor_hash() != first.config.sensor_hash():
            raise ValueError("the recordings describe different sensors, DMs or noise")
    if config is None and len({r.config.hash() for r in parts}) > 1:
        raise ValueError(
            "recordings at different conditions: pass config= to label the store (e.g. the "
            "MVM's config, mvm.config)"
        )
    offset, runs = 0, []
    for r in parts:
        runs.append(r.run - (r.run.min() if len(r) else 0) + offset)
        offset += int(r.strehl.shape[0])
    cat = dataclasses.replace(
        first,
        reconstructor=" / ".join(dict.fromkeys(r.reconstructor for r in parts)),
        measurements=np.concatenate([r.measurements for r in parts]),
        coefficients=np.concatenate([r.coefficients for r in parts]),
        run=np.concatenate(runs).astype(np.int64),
        step=np.concatenate([r.step for r in parts]),
        residual_rms=np.concatenate([r.residual_rms for r in parts]),
        strehl=np.zeros((0, 0), np.float32),  # per-run traces: not stored in a dataset
    )
    conditions = [
        {
            "r0_m": r.config.r0_m,
            "wind_ms": r.config.wind_ms,
            "runs": int(r.strehl.shape[0]),
            "frames": len(r),
            "loop_seed": r.seed,
            "reconstructor": r.reconstructor,
            "loop_config_hash": r.config.hash(),
        }
        for r in parts
    ]
    part = np.concatenate([np.full(len(r), i, np.int64) for i, r in enumerate(parts)])
    return cat, conditions, part


def write_recording(
    recording: Any,
    path: str | os.PathLike[str],
    chunk_size: int | None = None,
    val_fraction: float = VAL_FRACTION,
    overwrite: bool = False,
    progress: bool = True,
    config: Config | None = None,
) -> Dataset:
    """Store a :class:`nlwfs.LoopRecording` (frames recorded in closed loop with their DM-fit
    targets, :func:`nlwfs.record_closed_loop`) as a dataset that ``nlwfs train`` reads like a
    generated one: ``measurements`` the frames, ``coefficients`` the targets, ``sigma`` each
    target's RMS (rad). The split is by run: the last ``val_fraction`` of the runs (at least
    one, given two or more) are the validation set, so that no validation frame has a
    correlated neighbour from its own run in the training set; a single run is split per
    sample (seeded, as a generated set). The metadata's ``source`` says how the frames were
    recorded. Chunks are written and marked complete one by one, so an interrupted write leaves
    an incomplete store that :func:`open` refuses; it cannot be resumed (nothing here can
    recompute the frames): write it again with ``overwrite=True``. A list of recordings (the
    same sensor, e.g. one per seeing and wind condition) is stored as one set, its runs numbered
    apart so that the split by run stays one; ``source["parts"]`` lists each part's conditions.

    ``config``: the system the store is labelled with (default: the recording's own). The loop's
    seeing, wind and length are conditions of the recording (kept in ``source``), not of the
    sensor, while ``nlwfs train`` refuses an MVM whose config hash differs from the store's: to
    train a CNN+MVM on top of an MVM calibrated on, say, the preset's config, label the store
    with that config (``config=mvm.config``). It must describe the same sensor, DM and noise
    (:meth:`Config.sensor_hash`).
    """
    from .closed_loop import LoopRecording

    parts = list(recording) if isinstance(recording, list | tuple) else [recording]
    if not parts or not all(isinstance(r, LoopRecording) for r in parts):
        raise ValueError(
            "`recording` must be an nlwfs.LoopRecording or a list of them, got "
            f"{type(recording).__name__}"
        )
    conditions, part = None, None
    if len(parts) > 1:
        recording, conditions, part = _concatenate(parts, config)
    else:
        recording = parts[0]
    n = len(recording)
    if n < 2:
        raise ValueError(f"the recording holds {n} frames; a dataset needs at least 2")
    if not (isinstance(val_fraction, int | float) and 0.0 < float(val_fraction) < 1.0):
        raise ValueError(f"`val_fraction` must be in (0, 1), got {val_fraction!r}")
    cfg = recording.config
    if config is not None:
        if not isinstance(config, Config):
            raise ValueError(f"`config` must be an nlwfs.Config, got {type(config).__name__}")
        if config.sensor_hash() != cfg.sensor_hash():
            raise ValueError(
                "`config` describes another sensor, DM or noise than the recording's (sensor "
                f"hash {config.sensor_hash()} vs {cfg.sensor_hash()}); only the atmosphere and "
                "loop fields may differ"
            )
    label = cfg if config is None else config
    m, n_act = cfg.output_pixels, _num_actuators(cfg)
    meas = np.ascontiguousarray(recording.measurements, dtype=np.float32)
    coeffs = np.ascontiguousarray(recording.coefficients, dtype=np.float32)
    if meas.shape != (n, 2, m, m) or coeffs.shape != (n, n_act):
        raise ValueError(
            f"recording arrays {meas.shape} / {coeffs.shape} do not match its config "
            f"({(n, 2, m, m)} / {(n, n_act)})"
        )
    if not (np.isfinite(meas).all() and np.isfinite(coeffs).all()):
        raise ValueError("the recording holds NaN or infinite values")
    sigma = np.sqrt(np.mean(coeffs.astype(np.float64) ** 2, axis=1))
    runs = np.unique(recording.run)
    # Validation: the last val_fraction of the runs of each condition (part), at least one of
    # every part that has two or more, so that every condition is validated.
    part_of = np.zeros(n, np.int64) if part is None else part
    is_val = np.zeros(n, bool)
    val_runs: list[int] = []
    for q in np.unique(part_of):
        rq = np.unique(recording.run[part_of == q])
        if rq.size >= 2:
            last = rq[-max(1, round(float(val_fraction) * rq.size)) :]
            val_runs += [int(x) for x in last]
            is_val |= np.isin(recording.run, last)
    if is_val.any():
        split: tuple[NDArray[np.int64], NDArray[np.int64]] | None = (
            np.flatnonzero(~is_val).astype(np.int64),
            np.flatnonzero(is_val).astype(np.int64),
        )
        how = f"by run: {len(val_runs)} of {runs.size} runs validate (the last of each condition)"
    else:
        split = None
        how = "by sample (one run per condition), seeded"
    src = {
        "kind": "closed_loop",
        "reconstructor": recording.reconstructor,
        "loop_seed": recording.seed,
        "runs": [int(runs.min()), int(runs.max()), int(runs.size)],
        "skip": recording.skip,
        "every": recording.every,
        "iterations": cfg.iterations,
        # One condition, or None with the conditions of each part in `parts`.
        "r0_m": None if conditions else cfg.r0_m,
        "wind_ms": None if conditions else cfg.wind_ms,
        "outer_scale_m": cfg.outer_scale_m,
        "loop_config_hash": None if conditions else cfg.hash(),
        "photons": recording.photons,
        "regularisation": recording.regularisation,
        "split": how,
        "parts": conditions,
        "sampling": (
            f"closed loop ({recording.reconstructor}): "
            + (
                f"{len(conditions)} conditions (r0, v) = "
                + ", ".join(f"({c['r0_m'] * 100:g} cm, {c['wind_ms']:g} m/s)" for c in conditions)
                + f", {int(runs.size)} runs in all"
                if conditions
                else f"runs {int(runs.min())}..{int(runs.max())}"
            )
            + f" of nlwfs.closed_loop seed {recording.seed}, steps {recording.skip}, "
            f"{recording.skip + recording.every}, ...; frames as the reconstructor saw them, "
            "targets the regularised least-squares DM fit of the piston-free residual phase "
            f"(regularisation {recording.regularisation:g}); split {how}"
        ),
    }
    p = Path(path)
    if p.exists() and not (p.is_dir() and not any(p.iterdir())):
        _existing_store(p)
        if not overwrite:
            raise FileExistsError(
                f"dataset {str(p)!r} already exists; pass overwrite=True (--overwrite) to "
                "replace it"
            )
        shutil.rmtree(p)
    lo = float(max(sigma.min(), 1e-12))
    meta = _create(
        label,
        n,
        p,
        recording.seed,
        (lo, float(max(sigma.max(), lo))),
        chunk_size,
        None,
        source=src,
        split=split,
    )
    cs, token = meta["chunk_size"], meta["store_token"]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, desc=f"writing {p.name}", unit="frame", leave=False)
    try:
        for k in range(meta["num_chunks"]):
            a, b = k * cs, min(n, (k + 1) * cs)
            _commit_chunk(p, k, token, a, sigma[a:b], coeffs[a:b], meas[a:b])
            if bar is not None:
                bar.update(b - a)
    finally:
        if bar is not None:
            bar.close()
    return open(p)


# -- command line -------------------------------------------------------------------------------
def _cmd_generate(args: argparse.Namespace, config_from_args: Callable[..., Config]) -> int:
    cfg = config_from_args(args)
    t0 = time.perf_counter()
    ds, made = _generate(
        cfg,
        args.samples,
        args.out,
        seed=args.seed,
        rms_range=tuple(args.rms_range),
        workers=args.workers,
        chunk_size=args.chunk_size,
        resume=args.resume,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        executor=args.executor,
        highorder=None
        if args.highorder is None
        else {"fraction": args.highorder[0], "r0_range_m": list(args.highorder[1:])},
    )
    dt = time.perf_counter() - t0
    md = ds.metadata
    print(
        f"{len(ds)} samples ({md['n_train']} train / {md['n_val']} val) in {args.out}; "
        f"config {cfg.name!r} hash {md['config_hash']}, seed {md['seed']}; "
        f"{made} generated in {dt:.1f} s ({made / max(dt, 1e-9):.0f} samples/s)"
    )
    return 0


def _cmd_record(args: argparse.Namespace, config_from_args: Callable[..., Config]) -> int:
    from .closed_loop import record_closed_loop
    from .mvm import Mvm
    from .reconstructor import Reconstructor

    cfg = config_from_args(args)
    mvm = Mvm.load(args.mvm) if args.mvm else None
    rec_obj: Any
    if args.oracle:
        rec_obj = "oracle"
    elif args.model:
        rec_obj = Reconstructor.load(args.model, mvm=mvm)
    elif mvm is not None:
        rec_obj = mvm
    else:
        raise ValueError("pass the loop's reconstructor: --mvm, --model (with --mvm) or --oracle")
    conds = [cfg]
    if args.condition:
        conds = []
        for c in args.condition:
            try:
                r0_cm, v = (float(x) for x in c.split(":"))
            except ValueError:
                raise ValueError(f"--condition {c!r}: expected R0_CM:WIND_MS, e.g. 10:5") from None
            conds.append(cfg.replace(r0_m=r0_cm / 100.0, wind_ms=v))
    t0 = time.perf_counter()
    recs = [
        record_closed_loop(
            c,
            rec_obj,
            runs=args.runs,
            seed=args.seed,
            every=args.every,
            skip=args.skip,
            regularisation=args.regularisation,
            progress=not args.no_progress,
        )
        for c in conds
    ]
    rec = recs[0]
    # Labelled with the MVM's config when there is one (a CNN+MVM then trains on top of it).
    label = None
    if mvm is not None and mvm.config.sensor_hash() == cfg.sensor_hash():
        label = mvm.config.replace(name=cfg.name)
    if label is None and len(recs) > 1:
        label = cfg  # the conditions differ: the store carries the command line's config
    ds = write_recording(
        recs if len(recs) > 1 else rec,
        args.out,
        chunk_size=args.chunk_size,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        config=label,
    )
    md = ds.metadata
    tails = ", ".join(
        f"{r.strehl[:, -min(100, r.strehl.shape[1]) :].mean() * 100:.1f}" for r in recs
    )
    print(
        f"{len(ds)} frames ({md['n_train']} train / {md['n_val']} val) from "
        f"{args.runs * len(recs)} runs of {rec.reconstructor} in {args.out}; loop Strehl "
        f"{tails} % (last 100 steps); {time.perf_counter() - t0:.1f} s"
    )
    return 0


def _has_checksum(md: Any) -> bool:
    """Whether an array's codec chain (or, for a sharded array, its inner chunks' chain) ends
    with a crc32c checksum."""
    from zarr.codecs import Crc32cCodec, ShardingCodec

    codecs = tuple(md.codecs)
    if len(codecs) == 1 and isinstance(codecs[0], ShardingCodec):
        codecs = tuple(codecs[0].codecs)
    return bool(codecs) and isinstance(codecs[-1], Crc32cCodec)


def _dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def _cmd_info(args: argparse.Namespace) -> int:
    p = Path(args.path)
    meta = _meta_or_raise(p)
    missing, lost = _chunk_state(p, meta)
    cfg = Config.from_json(meta["config"])
    if args.json:
        lost_json = {str(k): v for k, v in lost.items()}
        doc = {**meta, "missing_chunks": missing, "lost_files": lost_json}
        print(json.dumps(doc, indent=2, sort_keys=True))
        return 0
    m = cfg.output_pixels
    print(f"{p}: nlwfs dataset, format {meta['format_version']}, nlwfs {meta['nlwfs_version']}")
    print(f"  config       {cfg.name!r}, hash {meta['config_hash']}, photons {meta['photons']:g}")
    print(f"  samples      {meta['n_samples']} ({meta['n_train']} train, {meta['n_val']} val)")
    print(f"  measurements (N, 2, {m}, {m}) float32")
    print(f"  coefficients (N, {meta['num_actuators']}) float32; sigma (N,) float64")
    lo, hi = meta["rms_range"]
    src = meta.get("source")
    if isinstance(src, dict):
        print(f"  source       {src.get('sampling', src.get('kind'))}")
        print(f"  sigma        the targets' RMS, [{lo:g}, {hi:g}] rad")
    else:
        print(f"  sigma        log-uniform on [{lo:g}, {hi:g}] rad, seed {meta['seed']}")
    done = meta["num_chunks"] - len(missing)
    print(f"  chunks       {done} of {meta['num_chunks']} complete ({meta['chunk_size']} samples)")
    print(f"  on disk      {_dir_bytes(p) / 2**20:.1f} MiB, created {meta['created_utc']}")
    if all(_has_checksum(md) for _, md in _layouts(p)):
        print("  checksums    crc32c on every chunk")
    else:
        print("  checksums    none (a store made before nlwfs checksummed its chunks)")
    if lost:
        print(f"  status       DAMAGED: {_lost_message(p, lost)}")
    if missing:
        print("  status       INCOMPLETE: finish with `nlwfs dataset generate ... --resume`")
    return 0 if not missing else 1


def add_cli(
    subparsers: Any,
    add_config_args: Callable[[argparse.ArgumentParser], None],
    config_from_args: Callable[[argparse.Namespace], Config],
) -> None:
    """Register ``nlwfs dataset generate``, ``record`` and ``info``."""
    d = subparsers.add_parser("dataset", help="generate or inspect CNN training sets")
    dsub = d.add_subparsers(dest="dataset_command", required=True)

    g = dsub.add_parser(
        "generate",
        help="simulate (coefficients, measurement) pairs into a zarr store",
        description="Random DM shapes (sigma log-uniform in --rms-range, coefficients ~ "
        "N(0, sigma^2)) and their noisy measurements, 80/20 train/validation split.",
    )
    add_config_args(g)
    g.add_argument("--samples", type=int, required=True, help="number of samples (paper: 80000)")
    g.add_argument("--out", required=True, help="output store, e.g. data/paper.zarr")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--workers", type=int, default=None, help="chunks in flight (default 2)")
    g.add_argument("--executor", choices=("thread", "process"), default="thread")
    g.add_argument("--chunk-size", type=int, default=None, help="samples per chunk")
    g.add_argument(
        "--rms-range",
        type=float,
        nargs=2,
        default=list(DEFAULT_RMS_RANGE),
        metavar=("LOW", "HIGH"),
        help="range of the per-sample coefficient RMS in rad (default 0.003 5)",
    )
    g.add_argument(
        "--highorder",
        type=float,
        nargs=3,
        metavar=("FRACTION", "R0_LOW", "R0_HIGH"),
        help="add turbulence beyond the DM's reach (r0 in m at 550 nm, log-uniform) to this "
        "fraction of the samples (default: none, as in the paper)",
    )
    how = g.add_mutually_exclusive_group()
    how.add_argument("--resume", action="store_true", help="finish an interrupted store")
    how.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.set_defaults(func=lambda a: _cmd_generate(a, config_from_args))

    r = dsub.add_parser(
        "record",
        help="record (frame, best DM command) pairs in closed loop into a zarr store",
        description="Runs the closed loop (r0, wind, iterations, photons from the config: "
        "--set r0_m=0.1 ...) with the given reconstructor and stores steps SKIP, SKIP+EVERY, "
        "... of each run: the frame the reconstructor saw and, as the target, the regularised "
        "least-squares DM fit of the piston-free residual phase. Split by run (the last 20 %% "
        "validate). nlwfs train reads the store like a generated one.",
    )
    add_config_args(r)
    who = r.add_mutually_exclusive_group()
    who.add_argument("--model", help="a CNN or CNN+MVM export (a CNN+MVM also needs --mvm)")
    who.add_argument("--oracle", action="store_true", help="the loop of the ideal DM fit")
    r.add_argument(
        "--mvm",
        help="the MVM (safetensors): the loop's reconstructor, or the MVM of a CNN+MVM --model",
    )
    r.add_argument(
        "--condition",
        action="append",
        metavar="R0_CM:WIND_MS",
        help="record at this seeing (r0 in cm at 550 nm) and wind (m/s) instead of the config's; "
        "repeatable: all conditions go into one store (e.g. Table 2's: --condition 20:0 "
        "--condition 20:5 ... --condition 6.7:10)",
    )
    r.add_argument("--runs", type=int, default=20, help="closed-loop runs per condition (20)")
    r.add_argument("--seed", type=int, default=0, help="closed_loop seed")
    r.add_argument("--every", type=int, default=10, help="keep every EVERY-th step")
    r.add_argument("--skip", type=int, default=0, help="first step kept")
    r.add_argument(
        "--regularisation",
        type=float,
        default=1e-2,
        help="Tikhonov weight of the target fit (default 1e-2)",
    )
    r.add_argument("--out", required=True, help="output store")
    r.add_argument("--chunk-size", type=int, default=None, help="frames per chunk")
    r.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=lambda a: _cmd_record(a, config_from_args))

    i = dsub.add_parser("info", help="describe a dataset store")
    i.add_argument("path")
    i.add_argument("--json", action="store_true", help="print the metadata as JSON")
    i.set_defaults(func=_cmd_info)
