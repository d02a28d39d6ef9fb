"""Type stubs of the Rust extension module (crates/pyext)."""

from typing import final

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Simulator",
    "Mvm",
    "Reconstructor",
    "validate_config",
    "num_threads",
    "cpu_features",
    "cnn_metadata",
    "closed_loop_record",
    "closed_loop_runs",
    "__version__",
]

__version__: str

def validate_config(config_json: str) -> None: ...
def num_threads() -> int: ...
def cpu_features() -> dict[str, object]: ...
def closed_loop_runs(
    config_json: str,
    kind: str,
    obj: object | None,
    seed: int,
    first_run: int,
    runs: int,
    photons: float | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.uint64]]: ...
def closed_loop_record(
    config_json: str,
    kind: str,
    obj: object | None,
    seed: int,
    first_run: int,
    runs: int,
    skip: int,
    every: int,
    photons: float | None = None,
    regularisation: float = 1e-2,
) -> tuple[
    NDArray[np.float32],
    NDArray[np.float32],
    NDArray[np.uint64],
    NDArray[np.uint64],
    NDArray[np.float32],
    NDArray[np.float32],
]: ...

@final
class Simulator:
    def __new__(cls, config_json: str) -> Simulator: ...
    @property
    def num_actuators(self) -> int: ...
    @property
    def num_measurements(self) -> int: ...
    @property
    def config_json(self) -> str: ...
    @property
    def pupil_mask(self) -> NDArray[np.bool_]: ...
    @property
    def valid_mask(self) -> NDArray[np.bool_]: ...
    @property
    def actuator_positions(self) -> NDArray[np.float64]: ...
    def dm_phase(self, coeffs: NDArray[np.float32]) -> NDArray[np.float64]: ...
    def pupil_images(self, phase: NDArray[np.float32]) -> NDArray[np.float64]: ...
    def measure_phase(
        self,
        phase: NDArray[np.float32] | NDArray[np.float64],
        photons: float | None = None,
        seed: int = 0,
    ) -> NDArray[np.float32]: ...
    def measure(
        self, coeffs: NDArray[np.float32], photons: float | None = None, seed: int = 0
    ) -> NDArray[np.float32]: ...
    def measure_batch(
        self,
        coeffs: NDArray[np.float32],
        photons: float | None = None,
        seed: int = 0,
        first_index: int = 0,
        extra_phase: NDArray[np.float32] | None = None,
    ) -> NDArray[np.float32]: ...
    def map_to_vector(self, maps: NDArray[np.float32]) -> NDArray[np.float32]: ...
    def vector_to_map(self, vectors: NDArray[np.float32]) -> NDArray[np.float32]: ...

@final
class Mvm:
    @staticmethod
    def calibrate(
        sim: Simulator,
        photons: float | None,
        seed: int,
        n_val: int,
        rms_lo: float,
        rms_hi: float,
        push_rad: float,
        alphas: list[float] | None = None,
    ) -> Mvm: ...
    @staticmethod
    def from_interaction_matrix(
        a: NDArray[np.float32], alpha: float, config_json: str, precision: str = "fp32"
    ) -> Mvm: ...
    @staticmethod
    def load(
        path: str, config_json: str | None = None, precision: str = "fp32", threads: int = 1
    ) -> Mvm: ...
    def save(self, path: str) -> None: ...
    @property
    def alpha(self) -> float: ...
    @property
    def num_actuators(self) -> int: ...
    @property
    def num_measurements(self) -> int: ...
    @property
    def config_json(self) -> str | None: ...
    @property
    def precision(self) -> str: ...
    @property
    def threads(self) -> int: ...
    @property
    def weight_bytes(self) -> int: ...
    @property
    def matrix(self) -> NDArray[np.float32]: ...
    @property
    def interaction_matrix(self) -> NDArray[np.float64]: ...
    @property
    def sweep(self) -> tuple[list[float], list[float]] | None: ...
    def apply(self, s: NDArray[np.float32]) -> NDArray[np.float32]: ...

def cnn_metadata(path: str) -> dict[str, str]: ...

@final
class Reconstructor:
    def __new__(
        cls,
        n: int,
        model_path: str | None,
        mvm: Mvm | None,
        precision: str = "fp32",
        threads: int = 1,
    ) -> Reconstructor: ...
    @property
    def mode(self) -> str: ...
    @property
    def n(self) -> int: ...
    @property
    def num_modes(self) -> int: ...
    @property
    def num_measurements(self) -> int: ...
    @property
    def precision(self) -> str: ...
    @property
    def threads(self) -> int: ...
    @property
    def metadata(self) -> dict[str, str]: ...
    def reconstruct(
        self, frames: NDArray[np.float32], images: bool = False
    ) -> NDArray[np.float32]: ...
