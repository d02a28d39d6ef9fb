"""Memory estimates before large allocations: a request that cannot fit raises ``MemoryError``
naming its size, instead of aborting the interpreter inside the Rust core (a failed allocation
there is an abort, SIGABRT, not an exception; issue #27 item 1)."""

from __future__ import annotations

__all__ = ["available_bytes", "require"]


def available_bytes() -> int | None:
    """Memory the system can give without swapping (Linux ``MemAvailable`` plus free swap), or
    None where it cannot be read (then nothing is refused)."""
    try:
        with open("/proc/meminfo") as f:
            info = {
                k.strip(): int(v.split()[0]) * 1024
                for k, v in (line.split(":", 1) for line in f if ":" in line)
            }
    except (OSError, ValueError):
        return None
    if "MemAvailable" not in info:
        return None
    return info["MemAvailable"] + info.get("SwapFree", 0)


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def require(nbytes: float, what: str) -> None:
    """``MemoryError`` if ``nbytes`` (an estimate of what ``what`` allocates) exceeds the memory
    available now."""
    avail = available_bytes()
    if avail is not None and nbytes > avail:
        raise MemoryError(
            f"{what} needs about {_gib(nbytes)} of memory; {_gib(avail)} is available "
            "(make the request smaller, or split it into batches)"
        )
