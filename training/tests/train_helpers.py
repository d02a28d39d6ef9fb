"""Test helpers: a tiny configuration, tiny simulated data in a fake dataset object, an MVM.

(A uniquely named module, not conftest, so that it cannot clash with other test folders.)
"""

from __future__ import annotations

import nlwfs
import numpy as np

TINY = dict(pupil_pixels=32, output_pixels=8, actuators_across=4, filter_halfwidth_lod=8)


def tiny_config(**extra) -> nlwfs.Config:
    return nlwfs.Config.preset("quick", **TINY, **extra)


class FakeArray:
    """A lazy-array stand-in: only slices and sorted integer arrays, records the rows read."""

    def __init__(self, a: np.ndarray) -> None:
        self._a = a
        self.shape = a.shape
        self.dtype = a.dtype
        self.reads: list[int] = []

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key):
        if isinstance(key, slice):
            out = self._a[key]
        else:
            idx = np.asarray(key)
            assert idx.ndim == 1 and idx.dtype.kind in "iu", "only 1-D integer indices"
            assert np.all(np.diff(idx) > 0), "indices must be sorted and unique"
            out = self._a[idx]
        self.reads.append(out.shape[0])
        return out.copy()


class FakeDataset:
    """The attributes of ``nlwfs.dataset.open(path)``, in memory."""

    def __init__(self, config, coefficients, measurements, sigma, train, val, seed=0) -> None:
        self.config = config
        self.measurements = FakeArray(measurements)
        self.coefficients = FakeArray(coefficients)
        self.sigma = FakeArray(sigma)
        self.train_indices = train
        self.val_indices = val
        self.metadata = {"config": config.to_json(), "config_hash": config.hash(), "seed": seed}

    def __len__(self) -> int:
        return self.measurements.shape[0]


def make_dataset(config, n: int = 400, seed: int = 0, rms=(0.02, 1.0)) -> FakeDataset:
    sim = nlwfs.Simulator(config)
    rng = np.random.default_rng(seed)
    sigma = np.exp(rng.uniform(np.log(rms[0]), np.log(rms[1]), n))
    coeffs = (rng.standard_normal((n, sim.num_actuators)) * sigma[:, None]).astype(np.float32)
    meas = sim.measure_batch(coeffs, photons=config.photons, seed=seed)
    perm = rng.permutation(n)
    n_val = n // 5
    return FakeDataset(
        config, coeffs, meas, sigma, np.sort(perm[n_val:]), np.sort(perm[:n_val]), seed
    )


def make_mvm_matrix(config, push: float = 0.3, alpha: float = 1e-2) -> np.ndarray:
    """Tikhonov least-squares reconstructor from a noiseless push-pull interaction matrix."""
    sim = nlwfs.Simulator(config)
    m = sim.num_actuators
    eye = np.eye(m, dtype=np.float32)
    a = (
        sim.to_vector(sim.measure_batch(push * eye)) - sim.to_vector(sim.measure_batch(-push * eye))
    ).T.astype(np.float64) / (2 * push)  # (n_meas, M)
    r = np.linalg.solve(a.T @ a + alpha * np.eye(m), a.T)
    return r.astype(np.float32)
