"""Training loop: learning, exact resume, NaN guard, checkpoint safety."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from nlwfs_train.data import TrainingData
from nlwfs_train.train import NonFiniteLossError, TrainConfig, load_checkpoint, train
from train_helpers import FakeDataset, make_dataset


def quiet(msg: str) -> None:
    pass


def small(**kw) -> TrainConfig:
    base = dict(mode="cnn", epochs=3, lr_step_epochs=1, progress=False, export=False)
    base.update(kw)
    return TrainConfig(**base)


def test_tiny_training_lowers_validation_loss(tmp_path, tiny_cfg):
    data = TrainingData(make_dataset(tiny_cfg, n=1500, seed=5), "cnn")
    cfg = small(epochs=6, lr_step_epochs=3, export=True)
    res = train(data, tmp_path, cfg, log=quiet)
    vals = [h["val_loss"] for h in res.history]
    assert vals[-1] < vals[0]
    assert res.best_val_loss < 0.9 * res.baseline["zero_val_loss"]
    assert res.best_epoch == min(range(6), key=lambda k: vals[k]) + 1
    p = res.paths
    for f in (p.checkpoint, p.history, p.curves, p.model, p.onnx):
        assert f.exists(), f
    assert p.curves.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*tmp*")), "temporary files left behind"


def _assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_resume_after_interrupted_epoch_is_exact(tmp_path, tiny_ds):
    data = TrainingData(tiny_ds, "cnn")
    cfg = small()
    train(data, tmp_path / "a", cfg, log=quiet)

    class Killed(Exception):
        pass

    def kill(epoch: int, batch: int) -> None:
        if epoch == 1 and batch == 2:
            raise Killed

    with pytest.raises(Killed):
        train(data, tmp_path / "b", cfg, callback=kill, log=quiet)
    assert load_checkpoint(tmp_path / "b" / "cnn.ckpt.pt")["epoch"] == 1
    with pytest.raises(FileExistsError, match="--resume"):
        train(data, tmp_path / "b", cfg, log=quiet)
    train(data, tmp_path / "b", cfg, resume=True, log=quiet)

    a = load_checkpoint(tmp_path / "a" / "cnn.ckpt.pt")
    b = load_checkpoint(tmp_path / "b" / "cnn.ckpt.pt")
    assert a["epoch"] == b["epoch"] == 3
    _assert_same_state(a["model"], b["model"])
    _assert_same_state(a["best_model"], b["best_model"])
    assert a["scheduler"] == b["scheduler"]
    for sa, sb in zip(
        a["optimizer"]["state"].values(), b["optimizer"]["state"].values(), strict=True
    ):
        _assert_same_state(sa, sb)
    assert [h["val_loss"] for h in a["history"]] == [h["val_loss"] for h in b["history"]]


def test_resume_extends_a_finished_run_exactly(tmp_path, tiny_ds):
    data = TrainingData(tiny_ds, "cnn")
    train(data, tmp_path / "a", small(epochs=3), log=quiet)
    train(data, tmp_path / "b", small(epochs=2), log=quiet)
    train(data, tmp_path / "b", small(epochs=3), resume=True, log=quiet)
    a = load_checkpoint(tmp_path / "a" / "cnn.ckpt.pt")
    b = load_checkpoint(tmp_path / "b" / "cnn.ckpt.pt")
    _assert_same_state(a["model"], b["model"])


def test_resume_refuses_other_settings(tmp_path, tiny_ds):
    data = TrainingData(tiny_ds, "cnn")
    train(data, tmp_path, small(epochs=1), log=quiet)
    with pytest.raises(ValueError, match="lr: checkpoint 0.001, now 0.002"):
        train(data, tmp_path, small(epochs=2, lr=2e-3), resume=True, log=quiet)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, tiny_cfg, tiny_ds):
    data = TrainingData(tiny_ds, "cnn")
    cfg = small(epochs=2)
    train(data, tmp_path, cfg, log=quiet)
    ckpt = tmp_path / "cnn.ckpt.pt"
    before = ckpt.read_bytes()

    meas = tiny_ds.measurements._a.copy()
    meas[tiny_ds.train_indices[7], 0, 3, 3] = float("nan")
    poisoned = FakeDataset(
        tiny_cfg,
        tiny_ds.coefficients._a,
        meas,
        tiny_ds.sigma._a,
        tiny_ds.train_indices,
        tiny_ds.val_indices,
    )
    bad = TrainingData(poisoned, "cnn")
    with pytest.raises(NonFiniteLossError, match="non-finite loss at epoch 3") as err:
        train(bad, tmp_path, dataclasses.replace(cfg, epochs=4), resume=True, log=quiet)
    assert "last good checkpoint" in str(err.value) and "epoch 2" in str(err.value)
    assert ckpt.read_bytes() == before
    # A fresh run that diverges at once says no checkpoint exists yet.
    with pytest.raises(NonFiniteLossError, match="none written yet"):
        train(bad, tmp_path / "fresh", cfg, log=quiet)
    assert not (tmp_path / "fresh" / "cnn.ckpt.pt").exists()


def test_bf16_autocast_trains(tmp_path, tiny_ds):
    data = TrainingData(tiny_ds, "cnn")
    res = train(data, tmp_path, small(epochs=1, precision="bf16", device="cpu"), log=quiet)
    assert res.history[0]["val_loss"] < 10
