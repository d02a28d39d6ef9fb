"""The training engine: device and precision selection, the split read once into memory with
targets computed once, equivalence with the streamed path, checkpoints on the CPU, the
torch.compile fallback, and DistributedDataParallel (torchrun, gloo) against one process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from nlwfs_train import device as devmod
from nlwfs_train.data import ResidentData, TrainingData, epoch_permutation
from nlwfs_train.train import TrainConfig, load_checkpoint, train


def quiet(msg: str) -> None:
    pass


def small(**kw) -> TrainConfig:
    base = dict(
        mode="cnn",
        epochs=2,
        lr_step_epochs=1,
        progress=False,
        export=False,
        device="cpu",
        precision="fp32",
    )
    base.update(kw)
    return TrainConfig(**base)


# -- device and precision ------------------------------------------------------------------------
def test_device_resolution():
    assert devmod.resolve_device("cpu") == torch.device("cpu")
    auto = devmod.resolve_device("auto")
    assert auto.type == ("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("gpu", "cuda:x", "tpu:0"):
        with pytest.raises(ValueError, match="device"):
            devmod.resolve_device(bad)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA GPU"):
            devmod.resolve_device("cuda")
        with pytest.raises(ValueError, match="no CUDA GPU"):
            devmod.resolve_device("cuda:1")
    with pytest.raises(ValueError, match="device must be"):
        TrainConfig(device="gpu")
    with pytest.raises(ValueError, match="precision must be"):
        TrainConfig(precision="int8")


@pytest.mark.parametrize("native", [False, True])
def test_precision_by_hardware_on_the_cpu(monkeypatch, native):
    monkeypatch.setattr(devmod, "cpu_native_bf16", lambda: native)
    cpu = torch.device("cpu")
    assert devmod.resolve_precision("auto", cpu) == ("bf16" if native else "fp32")
    assert devmod.resolve_precision("fp32", cpu) == "fp32"
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        devmod.resolve_precision("fp16", cpu)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        assert devmod.resolve_precision("bf16", cpu) == "bf16"
    slow = [x for x in w if "emulates" in str(x.message)]
    assert bool(slow) == (not native)
    if slow:
        assert devmod.BF16_CPU_SLOWDOWN in str(slow[0].message)  # the measured slowdown


def test_dist_environment(monkeypatch):
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    d = devmod.dist_from_env()
    assert (d.rank, d.world, d.active, d.main) == (0, 1, False, True)
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ValueError, match="bad torchrun environment"):
        devmod.dist_from_env()


# -- data read once -------------------------------------------------------------------------------
def test_resident_batches_equal_the_single_block_stream(tiny_ds):
    data = TrainingData(tiny_ds, "cnn", block_bytes=1 << 30)
    assert len(data._blocks) == 1
    res = ResidentData(data, "cpu", "cpu")
    for epoch in (0, 3):
        stream = list(data.train_batches(epoch, 7, 64))
        resident = list(res.train_batches(epoch, 7, 64))
        assert [b.x.shape[0] for b in stream] == [b.size for b in resident]
        for a, b in zip(stream, resident, strict=True):
            np.testing.assert_array_equal(a.x, b.x.numpy())
            np.testing.assert_array_equal(a.target, b.target.numpy())
            np.testing.assert_array_equal(a.c_power, b.c_power.numpy())
    p = epoch_permutation(data.train_indices.size, 0, 7)
    assert sorted(p.tolist()) == list(range(data.train_indices.size))
    assert not np.array_equal(p, epoch_permutation(data.train_indices.size, 1, 7))


def test_resident_shares_partition_each_global_batch(tiny_ds):
    data = TrainingData(tiny_ds, "cnn")
    res = ResidentData(data, "cpu", "cpu")
    whole = [b.target.numpy() for b in res.train_batches(1, 0, 50)]
    parts = [[b.target.numpy() for b in res.train_batches(1, 0, 50, r, 3)] for r in range(3)]
    for k, w in enumerate(whole):
        np.testing.assert_array_equal(np.concatenate([p[k] for p in parts]), w)
        assert all(parts[r][k].shape[0] >= w.shape[0] // 3 for r in range(3))
    vals = [b.target.numpy() for r in range(3) for b in res.val_batches(32, r, 3)]
    np.testing.assert_array_equal(np.concatenate(vals), res.val[1].numpy())


def test_resident_training_reads_the_store_once_and_equals_streaming(tmp_path, tiny_ds):
    data = TrainingData(tiny_ds, "cnn")
    a = train(data, tmp_path / "mem", small(epochs=3, in_memory="on"), log=quiet)
    rows = sum(tiny_ds.measurements.reads)
    assert rows == data.train_indices.size + data.val_indices.size  # once, for 3 epochs
    tiny_ds.measurements.reads.clear()
    b = train(data, tmp_path / "stream", small(epochs=3, in_memory="off"), log=quiet)
    assert sum(tiny_ds.measurements.reads) > 3 * data.train_indices.size
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k
    for ha, hb in zip(a.history, b.history, strict=True):
        assert ha["train_loss"] == hb["train_loss"]
        assert ha["val_loss"] == pytest.approx(hb["val_loss"], rel=1e-12)
        assert ha["samples_per_s"] > 0 and ha["device"] == "cpu" and ha["precision"] == "fp32"


def test_cnn_mvm_targets_are_computed_once(tmp_path, tiny_ds, tiny_mvm, monkeypatch):
    calls: list[int] = []
    orig = TrainingData.targets

    def counting(self, x, c):
        calls.append(x.shape[0])
        return orig(self, x, c)

    monkeypatch.setattr(TrainingData, "targets", counting)
    n = TrainingData(tiny_ds, "cnn+mvm", tiny_mvm)
    total = n.train_indices.size + n.val_indices.size
    train(n, tmp_path / "mem", small(mode="cnn+mvm", epochs=3, in_memory="on"), log=quiet)
    assert sum(calls) == total
    calls.clear()
    s = TrainingData(tiny_ds, "cnn+mvm", tiny_mvm)
    train(s, tmp_path / "stream", small(mode="cnn+mvm", epochs=3, in_memory="off"), log=quiet)
    assert sum(calls) == total  # streamed, but each sample's target is computed once


def test_checkpoint_is_on_the_cpu_and_records_the_run(tmp_path, tiny_ds):
    data = TrainingData(tiny_ds, "cnn")
    train(data, tmp_path, small(epochs=1), log=quiet)
    ck = load_checkpoint(tmp_path / "cnn.ckpt.pt")
    assert all(v.device.type == "cpu" for v in ck["model"].values())
    assert all(v.device.type == "cpu" for v in ck["best_model"].values())
    h = ck["history"][0]
    assert (h["device"], h["precision"], h["processes"]) == ("cpu", "fp32", 1)
    # precision and device are runtime settings: a resume may change them
    train(data, tmp_path, small(epochs=2, precision="auto", device="auto"), resume=True, log=quiet)


def test_compile_failure_falls_back_to_eager(tmp_path, tiny_ds, monkeypatch):
    def broken_compile(model, *a, **k):
        def run(*args, **kwargs):
            raise RuntimeError("no C++ compiler here")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    msgs: list[str] = []
    data = TrainingData(tiny_ds, "cnn")
    res = train(data, tmp_path / "c", small(compile="reduce-overhead"), log=msgs.append)
    ref = train(data, tmp_path / "e", small(), log=quiet)
    assert any("torch.compile failed" in m and "no C++ compiler" in m for m in msgs)
    assert [h["val_loss"] for h in res.history] == [h["val_loss"] for h in ref.history]


# -- DistributedDataParallel under torchrun ------------------------------------------------------
def _run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def test_torchrun_two_processes_equal_one(tmp_path, tiny_cfg):
    """2 processes (gloo, CPU) with the global batch split between them train the same network
    as one process, up to float rounding (synchronised BatchNorm, loss scaled by the global
    batch; also with a short last batch: 204 training samples in batches of 30)."""
    dataset = pytest.importorskip("nlwfs.dataset")
    pytest.importorskip("zarr")
    dataset.generate(tiny_cfg, 256, tmp_path / "d.zarr", seed=1, progress=False)
    args = "--data d.zarr --mode cnn --epochs 2 --lr-step 1 --batch-size 30 --device cpu"
    args += " --threads 1 --no-onnx --no-progress --precision fp32"
    _run([sys.executable, "-m", "nlwfs_train", *args.split(), "--out", "one"], tmp_path)
    run = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    two = _run([*run, "-m", "nlwfs_train", *args.split(), "--out", "two"], tmp_path)
    assert two.stdout.count("done: 2 epochs") == 1  # rank 0 reports
    h1 = json.loads((tmp_path / "one" / "cnn.history.json").read_text())["history"]
    h2 = json.loads((tmp_path / "two" / "cnn.history.json").read_text())["history"]
    assert [h["processes"] for h in h2] == [2, 2]
    for a, b in zip(h1, h2, strict=True):
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=1e-5)
        assert b["val_loss"] == pytest.approx(a["val_loss"], rel=1e-5)
    # The weights agree too, except the convolution biases in front of a BatchNorm and the
    # running means that follow them: their gradient is zero up to rounding, so Adam moves
    # them by normalised rounding noise (a random walk of ~lr per step, in one process as much
    # as in two); BatchNorm cancels the biases in training.
    w1 = load_checkpoint(tmp_path / "one" / "cnn.ckpt.pt")["model"]
    w2 = load_checkpoint(tmp_path / "two" / "cnn.ckpt.pt")["model"]
    assert w1.keys() == w2.keys()
    for k in w1:
        if (k.startswith("conv") and k.endswith(".bias") and k != "conv6.bias") or (
            k.endswith("running_mean")
        ):
            continue
        a, b = w1[k].double(), w2[k].double()
        assert float((a - b).abs().max()) <= 1e-3 * float(a.abs().max()) + 1e-9, k
