"""Where training runs: the device (CPU or a CUDA GPU), the arithmetic precision chosen by what
that hardware computes natively, and the process group of a ``torchrun`` launch.

- ``resolve_device("auto" | "cpu" | "cuda" | "cuda:N")``: ``auto`` is CUDA when torch sees a
  GPU, else the CPU. Under ``torchrun`` a bare ``cuda`` means ``cuda:LOCAL_RANK``.
- ``resolve_precision("auto" | "fp32" | "bf16" | "fp16", device)``: ``auto`` is bf16 on CUDA
  GPUs that support it and on CPUs with bf16 units (AMX-BF16, AVX-512-BF16), fp32 elsewhere.
  PyTorch emulates bf16 on other CPUs: forcing it there warns (8x slower per step on an AMD
  Zen 3, measured). fp16 (with a gradient scaler) is CUDA only.
- ``Dist``: rank, world size and local rank of this process (1 process when not launched by
  ``torchrun``); ``init_distributed`` opens the NCCL (CUDA) or gloo (CPU) process group.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import torch

__all__ = [
    "PRECISIONS",
    "BF16_CPU_SLOWDOWN",
    "Dist",
    "autocast_dtype",
    "cpu_native_bf16",
    "dist_from_env",
    "init_distributed",
    "parse_device",
    "resolve_device",
    "resolve_precision",
]

PRECISIONS = ("auto", "fp32", "bf16", "fp16")

#: Measured on a 2-core AMD EPYC Zen 3 (no bf16 units, avx2 tier), 2026-12-22: one training
#: step of 64 at the quick size, bf16 autocast against fp32, 2 threads
#: (`python -m nlwfs_train.bench --preset quick --threads 2 --batches 10`).
BF16_CPU_SLOWDOWN = (
    "bf16 autocast took 785 ms per step against 98 ms in fp32 (8x) on an AMD EPYC Zen 3"
)


def cpu_native_bf16() -> bool:
    """Whether this CPU computes bf16 in hardware (AMX-BF16 or AVX-512-BF16): nlwfs's own
    detection when available, else ``/proc/cpuinfo``."""
    try:
        from nlwfs.cpu import native_bf16

        return bool(native_bf16())
    except Exception:  # noqa: BLE001 - nlwfs absent or older: read the flags directly
        pass
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return bool(set(line.split()) & {"avx512_bf16", "amx_bf16"})
    except OSError:
        pass
    return False


def parse_device(spec: str | torch.device | None) -> tuple[str, int | None]:
    """``(kind, index)`` of a device string (``auto``, ``cpu``, ``cuda``, ``cuda:N``), without
    asking whether it exists; ``ValueError`` for anything else."""
    s = "auto" if spec is None else str(spec).strip().lower()
    if s in ("auto", "cpu", "cuda"):
        return s, None
    if s.startswith("cuda:") and s[5:].isdigit():
        return "cuda", int(s[5:])
    raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {spec!r}")


def resolve_device(spec: str | torch.device | None = "auto", local_rank: int = 0) -> torch.device:
    """A ``torch.device`` from ``auto``/``cpu``/``cuda``/``cuda:N``; ``ValueError`` when CUDA
    is asked for and not there, or the index is out of range."""
    kind, index = parse_device(spec)
    if kind == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(
            f"device {spec!r}: torch {torch.__version__} sees no CUDA GPU "
            f"(torch.version.cuda = {torch.version.cuda}); use --device cpu or auto"
        )
    count = torch.cuda.device_count()
    if index is None:
        index = int(local_rank) % count
    if not 0 <= index < count:
        raise ValueError(f"device {spec!r}: only {count} CUDA device(s) (0..{count - 1})")
    return torch.device("cuda", index)


def resolve_precision(spec: str, device: torch.device, warn: bool = True) -> str:
    """``fp32``, ``bf16`` or ``fp16`` for ``spec`` on ``device`` (see the module docstring)."""
    s = str(spec).strip().lower()
    if s not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {spec!r}")
    if device.type == "cuda":
        if s == "auto":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
        if s == "bf16" and not torch.cuda.is_bf16_supported():
            raise ValueError(f"{torch.cuda.get_device_name(device)} does not support bf16")
        return s
    if s == "auto":
        return "bf16" if cpu_native_bf16() else "fp32"
    if s == "fp16":
        raise ValueError("precision fp16 needs a CUDA device (use fp32 or bf16 on the CPU)")
    if s == "bf16" and warn and not cpu_native_bf16():
        warnings.warn(
            "bf16 forced on a CPU without bf16 units (no AMX-BF16 / AVX-512-BF16): PyTorch "
            f"emulates it, much slower than fp32 ({BF16_CPU_SLOWDOWN}); --precision auto "
            "chooses fp32 here",
            RuntimeWarning,
            stacklevel=2,
        )
    return s


def autocast_dtype(precision: str) -> torch.dtype | None:
    """The autocast dtype of a resolved precision (``None``: no autocast, fp32)."""
    return {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]


@dataclass(frozen=True)
class Dist:
    """This process's place in a ``torchrun`` launch (rank 0 of 1 otherwise)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        """Whether this process writes files and logs (rank 0)."""
        return self.rank == 0


def dist_from_env() -> Dist:
    """The ``RANK``/``WORLD_SIZE``/``LOCAL_RANK`` that ``torchrun`` sets (defaults 0/1/0)."""
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
    except ValueError as e:
        raise ValueError(f"RANK / WORLD_SIZE / LOCAL_RANK must be integers: {e}") from None
    if world < 1 or not 0 <= rank < world:
        raise ValueError(f"bad torchrun environment: RANK {rank}, WORLD_SIZE {world}")
    return Dist(rank, world, local)


def init_distributed(dist: Dist, device: torch.device) -> None:
    """Open the default process group of a multi-process launch (NCCL on CUDA, gloo on the
    CPU); nothing for a single process or when already open."""
    import torch.distributed as td

    if not dist.active or td.is_initialized():
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
        td.init_process_group("nccl", device_id=device)
    else:
        td.init_process_group("gloo")
