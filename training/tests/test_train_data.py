"""Data adapter: lazy block reads, deterministic shuffling, cnn+mvm targets, hash checks."""

from __future__ import annotations

import nlwfs
import numpy as np
import pytest
from nlwfs_train.data import TrainingData
from nlwfs_train.mvm import load_mvm
from train_helpers import make_dataset, tiny_config


def test_blocks_are_bounded_and_cover_each_sample_once(tiny_ds):
    sample_bytes = 2 * 8 * 8 * 4
    data = TrainingData(tiny_ds, "cnn", block_bytes=50 * sample_bytes)
    assert data.block_samples == 50
    seen = []
    for b in data.train_batches(epoch=0, seed=0, batch_size=64):
        assert b.x.shape[0] <= 64
        seen.append(b.target)
    # every read of the lazy arrays is at most one block
    assert max(tiny_ds.measurements.reads) <= 50
    got = np.concatenate(seen)
    want = tiny_ds.coefficients._a[data.train_indices]
    assert got.shape == want.shape
    np.testing.assert_array_equal(np.unique(got, axis=0), np.unique(want, axis=0))
    sizes = [len(s) for s in seen]
    assert all(s == 64 for s in sizes[:-1])


def test_shuffling_is_deterministic(tiny_ds):
    data = TrainingData(tiny_ds, "cnn", block_bytes=1 << 20)

    def order(epoch, seed):
        return np.concatenate([b.c_power for b in data.train_batches(epoch, seed, 64)])

    np.testing.assert_array_equal(order(0, 0), order(0, 0))
    assert not np.array_equal(order(0, 0), order(1, 0))
    assert not np.array_equal(order(0, 0), order(0, 1))


def test_cnn_mvm_target_is_residual_of_mvm(tiny_cfg, tiny_ds, tiny_mvm):
    data = TrainingData(tiny_ds, "cnn+mvm", tiny_mvm)
    idx = data.val_indices[:10]
    b = data.load(idx)
    sim = nlwfs.Simulator(tiny_cfg)
    s = tiny_ds.measurements._a[idx]
    c = tiny_ds.coefficients._a[idx]
    expect = c - sim.to_vector(s) @ tiny_mvm.matrix.T
    np.testing.assert_allclose(b.target, expect, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(b.c_power, np.mean(c.astype(np.float64) ** 2, axis=1), rtol=1e-6)


def test_config_hash_mismatch_data_vs_mvm_is_refused(tiny_ds, tiny_mvm):
    other = tiny_config(beta=1.0)
    wrong = load_mvm(tiny_mvm.matrix, config_hash=other.hash())
    with pytest.raises(ValueError, match="config hash mismatch"):
        TrainingData(tiny_ds, "cnn+mvm", wrong)
    with pytest.raises(ValueError, match="needs an MVM"):
        TrainingData(tiny_ds, "cnn+mvm", None)


def test_dataset_metadata_hash_must_match_its_config(tiny_cfg):
    ds = make_dataset(tiny_cfg, n=20)
    ds.metadata["config_hash"] = "0123456789abcdef"
    with pytest.raises(ValueError, match="does not match its config"):
        TrainingData(ds, "cnn")


def test_mvm_file_formats(tmp_path, tiny_cfg, tiny_mvm):
    from safetensors.numpy import save_file

    np.savez(tmp_path / "r.npz", matrix=tiny_mvm.matrix, config_hash=tiny_cfg.hash())
    save_file({"matrix": tiny_mvm.matrix}, tmp_path / "r.safetensors", {"config_hash": "abc"})
    np.save(tmp_path / "r.npy", tiny_mvm.matrix)
    a = load_mvm(tmp_path / "r.npz")
    assert a.config_hash == tiny_cfg.hash() and a.file_sha256
    if not hasattr(nlwfs, "Mvm"):
        assert load_mvm(tmp_path / "r.safetensors").config_hash == "abc"
    with pytest.raises(ValueError, match="no config hash"):
        load_mvm(tmp_path / "r.npy")
    c = load_mvm(tmp_path / "r.npy", config_hash=tiny_cfg.hash())
    assert c.identity()["matrix_sha256"] == a.identity()["matrix_sha256"]


def test_real_dataset_store(tmp_path, tiny_cfg):
    """The adapter on a real ``nlwfs.dataset`` store (skipped while that module is absent)."""
    dataset = pytest.importorskip("nlwfs.dataset")
    pytest.importorskip("zarr")
    ds = dataset.generate(tiny_cfg, 96, tmp_path / "d.zarr", seed=1, progress=False)
    data = TrainingData(tmp_path / "d.zarr", "cnn", block_bytes=40 * 2 * 8 * 8 * 4)
    assert data.config_hash == tiny_cfg.hash() == ds.metadata["config_hash"]
    rows = sum(b.x.shape[0] for b in data.train_batches(0, 0, 16))
    assert rows == len(ds.train_indices)
    b = data.load(data.val_indices)
    np.testing.assert_array_equal(b.target, np.asarray(ds.coefficients[ds.val_indices]))
