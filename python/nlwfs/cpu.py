"""Which CPU features nlwfs detected and which kernel tier each component runs.

The Rust core reads the CPU once per process and runs every hot kernel at the highest tier the
CPU supports (``portable`` < ``avx2`` < ``avx512`` < ``avx512vnni`` < ``amx``), capped by the
environment variable ``NLWFS_ISA`` (set it before ``import nlwfs``; an unknown value raises
``ValueError`` at import). Benchmarks print :func:`cpu_summary` next to their numbers.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path
from typing import Any

from . import _native


def _cpu_model() -> str:
    """The model name, with the family and model numbers (VMs often show only "AMD EPYC")."""
    info: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    name = info.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in info and "model" in info:
        name += f" (family {info['cpu family']}, model {info['model']})"
    return name


def native_bf16() -> bool:
    """Whether this CPU computes bf16 in hardware (AVX-512-BF16 or AMX-BF16 in
    ``/proc/cpuinfo``): where it does not (AMD Zen 3 and older, most AVX2-only CPUs), PyTorch
    emulates bf16 autocast: 11.3x slower than fp32 per training step on an AMD Zen 3
    (``python -m nlwfs_train.bench --preset quick``, 2026-12-22)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            return bool(flags & {"avx512_bf16", "amx_bf16"})
    return False


def cpu_features() -> dict[str, object]:
    """What the CPU has and which kernel tier runs.

    Returns a dict: ``cpu`` (model name), ``arch``, ``features`` (name -> bool: avx2, fma,
    avx512f/bw/vl/dq, avx512vnni, avx_vnni, amx_tile, amx_int8, amx_permitted), ``best`` (the
    CPU's highest tier), ``requested`` (``NLWFS_ISA`` or None), ``tier`` (what runs: the lower
    of the two) and ``components`` (kernel family -> the tier it runs; a family without a
    variant at ``tier`` runs its highest one below).
    """
    d = dict(_native.cpu_features())
    d = {"cpu": _cpu_model(), **d}
    return d


def cpu_summary() -> str:
    """One line for benchmark output: CPU model, the tier that runs and the CPU's best."""
    d = cpu_features()
    req = f", NLWFS_ISA={d['requested']}" if d["requested"] else ""
    return f"{d['cpu']}; kernel tier {d['tier']} (CPU best {d['best']}{req})"


def machine_info() -> dict[str, Any]:
    """CPU model, cores, memory, OS, Python and nlwfs versions of this machine (the report's and
    the model manifests' stamp)."""
    from . import __version__

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        cores = os.cpu_count()
    return {
        "cpu": cpu,
        "cores": cores,
        "memory_gib": mem,
        "os": platform.platform(),
        "python": sys.version.split()[0],
        "nlwfs": __version__,
        "cnn_backend": "rust",  # nlwfs.Reconstructor (nlwfs.reproduce.cnn_backend)
    }
