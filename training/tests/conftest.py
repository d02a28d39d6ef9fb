"""Fixtures for the nlwfs_train tests (helpers live in train_helpers.py)."""

from __future__ import annotations

import importlib.util

import pytest

if importlib.util.find_spec("torch") is None:  # nlwfs without the training extras: skip all
    collect_ignore_glob = ["test_*.py"]
else:
    import torch
    from train_helpers import FakeDataset, make_dataset, make_mvm_matrix, tiny_config


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)  # deterministic and fair on a shared 2-core machine
    yield


@pytest.fixture(scope="session")
def tiny_cfg():
    return tiny_config()


@pytest.fixture(scope="session")
def tiny_arrays(tiny_cfg):
    ds = make_dataset(tiny_cfg, n=400, seed=0)
    return ds


@pytest.fixture
def tiny_ds(tiny_cfg, tiny_arrays):
    """A fresh FakeDataset (fresh read logs) over the shared arrays."""
    a = tiny_arrays
    return FakeDataset(
        tiny_cfg,
        a.coefficients._a,
        a.measurements._a,
        a.sigma._a,
        a.train_indices,
        a.val_indices,
    )


@pytest.fixture(scope="session")
def tiny_mvm(tiny_cfg):
    from nlwfs_train.mvm import load_mvm

    return load_mvm(make_mvm_matrix(tiny_cfg), config_hash=tiny_cfg.hash())
