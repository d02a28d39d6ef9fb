"""One rule for integer arguments (issue #27, item 19): a Python ``int`` or a numpy integer,
never a ``bool``, a float or a string, inside a stated range; anything else is a ``ValueError``
naming the argument. (Before: ``first_index=1.5`` ran as 1, ``first_index='3'`` was accepted,
``2**64 - 1`` wrapped around, ``calibrate(seed=1.7)`` was truncated, while ``measure(seed=1.0)``
was refused.)"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["U64_MAX", "integer"]

#: Seeds and noise-stream indices are unsigned 64-bit in the core.
U64_MAX = 2**64 - 1


def integer(name: str, value: Any, lo: int = 0, hi: int = U64_MAX) -> int:
    """``value`` as an ``int`` in ``[lo, hi]``, or a ``ValueError`` naming ``name``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise ValueError(f"`{name}` must be an integer, got {value!r} ({type(value).__name__})")
    v = int(value)
    if not lo <= v <= hi:
        raise ValueError(f"`{name}` must be in [{lo}, {hi}], got {v}")
    return v
