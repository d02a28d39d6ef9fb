"""Command line: ``nlwfs_train.cli.main(argv)`` and ``python -m nlwfs_train``."""

from __future__ import annotations

import subprocess
import sys

import nlwfs_train.data
import numpy as np
import pytest
from nlwfs_train.cli import main
from nlwfs_train.train import load_checkpoint
from train_helpers import tiny_config


@pytest.fixture
def fake_store(monkeypatch, tiny_ds):
    monkeypatch.setattr(nlwfs_train.data, "open_dataset", lambda path: tiny_ds)
    return "data/tiny.zarr"


@pytest.fixture
def mvm_npz(tmp_path, tiny_cfg, tiny_mvm):
    p = tmp_path / "mvm.npz"
    np.savez(p, matrix=tiny_mvm.matrix, config_hash=tiny_cfg.hash())
    return str(p)


def test_cli_train_resume_and_export(tmp_path, fake_store, mvm_npz, capsys):
    out = str(tmp_path / "models")
    base = ["--data", fake_store, "--mode", "cnn+mvm", "--mvm", mvm_npz, "--out", out]
    opts = ["--no-progress", "--no-onnx", "--seed", "1", "--threads", "1"]
    assert main([*base, "--epochs", "1", *opts]) == 0
    assert "best validation J" in capsys.readouterr().out
    ckpt = tmp_path / "models" / "cnn_mvm.ckpt.pt"
    assert load_checkpoint(ckpt)["epoch"] == 1
    assert main([*base, "--epochs", "1", *opts]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main([*base, "--epochs", "2", "--resume", *opts]) == 0
    assert load_checkpoint(ckpt)["epoch"] == 2
    assert main([*base, "--export-only", *opts]) == 0
    assert (tmp_path / "models" / "cnn_mvm.safetensors").exists()


def test_cli_refuses_mvm_of_another_config(tmp_path, fake_store, tiny_mvm, capsys):
    p = tmp_path / "other.npz"
    np.savez(p, matrix=tiny_mvm.matrix, config_hash=tiny_config(beta=1.0).hash())
    rc = main(["--data", fake_store, "--mvm", str(p), "--out", str(tmp_path), "--no-progress"])
    assert rc == 2
    assert "config hash mismatch" in capsys.readouterr().err


def test_cli_needs_mvm_for_cnn_mvm(tmp_path, fake_store, capsys):
    assert main(["--data", fake_store, "--out", str(tmp_path)]) == 2
    assert "needs --mvm" in capsys.readouterr().err


def test_module_entry_point_and_lazy_torch():
    r = subprocess.run(
        [sys.executable, "-m", "nlwfs_train", "--help"], capture_output=True, text=True
    )
    assert r.returncode == 0 and "--resume" in r.stdout and "--bf16" in r.stdout
    code = "import sys, nlwfs_train, nlwfs_train.cli; assert 'torch' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_add_cli_hooks_into_a_parent_parser(tmp_path, fake_store, mvm_npz):
    import argparse

    from nlwfs_train.cli import add_cli

    parser = argparse.ArgumentParser(prog="nlwfs")
    sub = parser.add_subparsers(dest="command", required=True)
    add_cli(sub)
    args = parser.parse_args(
        ["train", "--data", fake_store, "--mvm", mvm_npz, "--out", str(tmp_path)]
        + ["--epochs", "1", "--no-progress", "--no-onnx", "--threads", "1"]
    )
    assert args.func(args) == 0
    assert (tmp_path / "cnn_mvm.safetensors").exists()


def test_trains_on_a_closed_loop_recording(tmp_path, capsys):
    """Issue #21: frames recorded in closed loop (nlwfs.record_closed_loop, stored by
    nlwfs.dataset.write_recording) are a training set like a generated one: nlwfs_train reads
    the store, fits it (the training J falls), validates on the held-out runs and exports a
    model the real-time reconstructor loads for that config."""
    import re

    import nlwfs
    from nlwfs import dataset as D

    cfg = tiny_config()
    mvm = nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=0, n_val=50)
    mvm.save(tmp_path / "m.safetensors")
    loop = cfg.replace(r0_m=0.15, wind_ms=10.0, iterations=100)  # bad seeing: not the MVM's
    rec = nlwfs.record_closed_loop(loop, mvm, runs=10, seed=1, every=1, skip=10, progress=False)
    # Labelled with the MVM's config, so that the CNN+MVM trains on top of that MVM.
    D.write_recording(rec, tmp_path / "r.zarr", progress=False, config=mvm.config)
    args = ["--data", str(tmp_path / "r.zarr"), "--mode", "cnn+mvm", "--name", "loop"]
    args += ["--mvm", str(tmp_path / "m.safetensors"), "--out", str(tmp_path / "models")]
    args += ["--epochs", "3", "--no-progress", "--no-onnx", "--threads", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    train_j = [float(x) for x in re.findall(r"train J ([\d.]+)", out)]
    val_j = [float(x) for x in re.findall(r"val J ([\d.]+)", out)]
    assert len(train_j) == 3 and train_j[-1] < 0.8 * train_j[0], out[-1500:]
    assert len(val_j) == 3 and all(np.isfinite(val_j))
    r = nlwfs.Reconstructor.load(tmp_path / "models" / "loop.safetensors", mvm=mvm)
    c = r.reconstruct(rec.measurements[0])
    assert c.shape == (nlwfs.Simulator(cfg).num_actuators,) and np.isfinite(c).all()


def test_init_starts_from_a_checkpoint(tmp_path, fake_store, mvm_npz, capsys):
    """--init CKPT: the run starts from that checkpoint's best weights (at a learning rate of
    1e-12 the result is the same network); a checkpoint of another mode is refused by name."""
    import nlwfs

    base = ["--data", fake_store, "--out", str(tmp_path), "--no-progress", "--no-onnx"]
    base += ["--threads", "1", "--mode", "cnn", "--epochs", "1"]
    assert main([*base, "--name", "a"]) == 0
    ck = str(tmp_path / "a.ckpt.pt")
    assert main([*base, "--name", "b", "--lr", "1e-12", "--init", ck]) == 0
    assert "initialised from" in capsys.readouterr().out
    assert main([*base, "--name", "c", "--lr", "1e-12"]) == 0
    # The learned weights (not the BatchNorm running statistics, re-averaged over one more
    # epoch): b's are a's best to within Adam's 1e-12 steps; c, a fresh start, has others.
    w = {k: load_checkpoint(tmp_path / f"{k}.ckpt.pt")["best_model"] for k in "abc"}
    learned = [k for k in w["a"] if "running" not in k and "num_batches" not in k]
    assert learned
    for k in learned:
        scale = float(w["a"][k].abs().max()) + 1e-12
        assert float((w["b"][k] - w["a"][k]).abs().max()) < 1e-6 * scale, k
    # a took 5 Adam steps of ~1e-3 from the seeded start that c kept.
    assert max(float((w["c"][k] - w["a"][k]).abs().max()) for k in learned) > 1e-3
    x = np.zeros((2, 8, 8), np.float32)
    assert nlwfs.Reconstructor.load(tmp_path / "b.safetensors").reconstruct(x).shape == (16,)
    capsys.readouterr()
    other = [*base[:-4], "--mode", "cnn+mvm", "--mvm", mvm_npz, "--epochs", "1", "--name", "d"]
    assert main([*other, "--init", ck]) == 2
    assert "mode" in capsys.readouterr().err
