"""nlwfs_train: PyTorch training of the nlwfs CNN and CNN+MVM reconstructors.

Landman & Haffert 2020 (sections 2.2, 2.3, 3.2). The ``nlwfs`` package never imports torch; this
one does, lazily: importing ``nlwfs_train`` (or ``nlwfs_train.cli``) is cheap, and the names
below load their modules on first use.

- ``ReconstructorCNN`` / ``FoldedCNN`` / ``expected_parameters`` (``nlwfs_train.model``)
- ``TrainingData`` (``nlwfs_train.data``), ``load_mvm`` (``nlwfs_train.mvm``)
- ``TrainConfig``, ``NonFiniteLossError`` and ``nlwfs_train.train.train`` (the loop)
- ``export_model``, ``export_checkpoint``, ``load_exported`` (``nlwfs_train.export``)
- ``main`` (``nlwfs_train.cli``): the ``nlwfs train`` command line
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "ReconstructorCNN": "model",
    "FoldedCNN": "model",
    "expected_parameters": "model",
    "count_parameters": "model",
    "TrainingData": "data",
    "load_mvm": "mvm",
    "MvmMatrix": "mvm",
    "TrainConfig": "train",
    "NonFiniteLossError": "train",
    "export_model": "export",
    "export_checkpoint": "export",
    "load_exported": "export",
    "main": "cli",
}

__all__ = ["__version__", *sorted(_LAZY)]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
