"""One rule for integer arguments (issue #27, item 19): a Python ``int`` or a numpy integer,
never a ``bool``, a float or a string, inside a stated range; anything else is a ``ValueError``
naming the argument. (Before: ``first_index=1.5`` ran as 1, ``first_index='3'`` was accepted,
``2**64 - 1`` wrapped around, ``calibrate(seed=1.7)`` was truncated, while ``measure(seed=1.0)``
was refused.)"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["MAX_PHOTONS", "U64_MAX", "integer", "photons"]

#: Seeds and noise-stream indices are unsigned 64-bit in the core.
U64_MAX = 2**64 - 1
#: Photons per frame at most, as in Config: 3.4e38 gave all-zero frames (issue #27, item 10).
MAX_PHOTONS = 1e18


def integer(name: str, value: Any, lo: int = 0, hi: int = U64_MAX) -> int:
    """``value`` as an ``int`` in ``[lo, hi]``, or a ``ValueError`` naming ``name``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise ValueError(f"`{name}` must be an integer, got {value!r} ({type(value).__name__})")
    v = int(value)
    if not lo <= v <= hi:
        raise ValueError(f"`{name}` must be in [{lo}, {hi}], got {v}")
    return v


def photons(value: Any, config: Any = None) -> float | None:
    """A per-call photon count: ``None`` (noiseless) or a number in ``(0, 1e18]``; with a
    ``config``, ``"config"`` means ``config.photons``. Anything else is a ``ValueError``."""
    ph = (
        config.photons
        if (config is not None and isinstance(value, str) and value == "config")
        else value
    )
    if ph is None:
        return None
    try:
        p = float(ph)
    except (TypeError, ValueError):
        p = float("nan")
    if not np.isfinite(p) or p <= 0 or p > MAX_PHOTONS:
        raise ValueError(f"`photons` must be a number in (0, 1e18] or None, got {value!r}")
    return p
