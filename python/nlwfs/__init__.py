"""nlwfs: nonlinear wavefront reconstruction for Fourier-based wavefront sensors.

A Rust core (g-ODWFS optics, deformable mirror, photon noise, atmosphere, MVM and CNN
reconstructors) with a numpy-in, numpy-out Python front. Reproduces Landman & Haffert 2020.
"""

from . import _native, dataset
from .closed_loop import LoopRecording, LoopResult, closed_loop, record_closed_loop
from .config import PRESETS, Config
from .cpu import cpu_features
from .mvm import Mvm
from .reconstructor import Reconstructor
from .simulator import Simulator

__version__ = _native.__version__

__all__ = [
    "Config",
    "LoopRecording",
    "LoopResult",
    "Mvm",
    "PRESETS",
    "Reconstructor",
    "Simulator",
    "__version__",
    "closed_loop",
    "cpu_features",
    "dataset",
    "record_closed_loop",
]
