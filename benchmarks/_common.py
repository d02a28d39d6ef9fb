"""What the Python benchmarks share: the description of the machine that every result file
carries, and the numpy BLAS thread setter (issue #24: one copy instead of one per script).

Import it from a script beside it (``benchmarks/`` is the script's directory, hence on
``sys.path``): ``from _common import machine_info``.
"""

from __future__ import annotations

import ctypes
import glob
import os
import platform
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import nlwfs
import numpy as np

__all__ = ["BlasThreads", "cpu_model", "loadavg", "lscpu", "machine_info"]


def lscpu() -> dict[str, str]:
    """``lscpu``'s fields (empty where it is missing)."""
    try:
        out = subprocess.run(
            ["lscpu"], capture_output=True, text=True, timeout=10, check=False
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    info = {}
    for line in out.splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            info[k.strip()] = v.strip()
    return info


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (else what ``platform`` knows)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def loadavg() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (``None`` where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def machine_info(versions: dict[str, str] | None = None) -> dict[str, Any]:
    """The machine, the kernel tier nlwfs runs at, and the package versions (nlwfs and numpy,
    plus ``versions``), stamped with the date: the header of every benchmark result file."""
    ls = lscpu()
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None
    cpu = nlwfs.cpu_features()
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_model": ls.get("Model name") or cpu_model(),
        "cpu_features": cpu,
        "kernel_tier": cpu["tier"],
        "cpus": os.cpu_count(),
        "cpus_usable": affinity,
        "caches": {k: ls[k] for k in ("L1d cache", "L2 cache", "L3 cache") if k in ls},
        "hypervisor": ls.get("Hypervisor vendor"),
        "load_average_start": loadavg(),
        "versions": {"nlwfs": nlwfs.__version__, "numpy": np.__version__, **(versions or {})},
        "date": time.strftime("%Y-%m-%d %H:%M:%S %z"),
    }


class BlasThreads:
    """Sets numpy's BLAS thread count at run time: threadpoolctl when installed, else the
    OpenBLAS library bundled with the numpy wheel (scipy-openblas), through ctypes."""

    def __init__(self) -> None:
        self._set: Callable[[int], None] | None = None
        self.note = "numpy BLAS threads not controllable (default pool)"
        try:
            from threadpoolctl import ThreadpoolController

            blas = ThreadpoolController().select(user_api="blas")
            if blas.lib_controllers:

                def set_tp(n: int, blas=blas) -> None:
                    for lc in blas.lib_controllers:
                        lc.set_num_threads(n)

                self._set = set_tp
                self.note = "threadpoolctl: " + ", ".join(
                    f"{lc.internal_api} {lc.filepath}" for lc in blas.lib_controllers
                )
                return
        except ImportError:
            pass
        libdir = Path(np.__file__).resolve().parent.parent / "numpy.libs"
        for lib in sorted(glob.glob(str(libdir / "libscipy_openblas*.so*"))):
            try:
                h = ctypes.CDLL(lib)
            except OSError:
                continue
            for sym in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads"):
                fn = getattr(h, sym, None)
                if fn is not None:
                    fn.argtypes = [ctypes.c_int]
                    self._set = fn
                    self.note = f"{os.path.basename(lib)}:{sym}"
                    return

    @property
    def ok(self) -> bool:
        """Whether the thread count can be set."""
        return self._set is not None

    def __call__(self, n: int) -> None:
        if self._set is not None:
            self._set(int(n))
