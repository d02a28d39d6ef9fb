"""Export: folded network == trained eval network (independent numpy forward), metadata,
int8 calibration, ONNX, config-hash checks."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from nlwfs_train.data import TrainingData
from nlwfs_train.export import export_checkpoint, export_model, load_exported
from nlwfs_train.model import ReconstructorCNN, fold_batchnorm
from nlwfs_train.mvm import load_mvm
from nlwfs_train.train import TrainConfig, train
from safetensors import safe_open
from safetensors.numpy import load_file
from train_helpers import make_dataset, make_mvm_matrix, tiny_config

# The paper's layer sequence, written out independently of the package: (stride, padding).
PAPER_CONVS = [(1, 1), (1, 1), (2, 1), (1, 1), (1, 1), (1, 0)]


def conv2d_np(a, w, b, stride, pad):
    bsz, _, h, wd = a.shape
    o, _, kh, kw = w.shape
    ap = np.pad(a, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
    ho = (h + 2 * pad - kh) // stride + 1
    wo = (wd + 2 * pad - kw) // stride + 1
    out = np.zeros((bsz, o, ho, wo))
    for ky in range(kh):
        for kx in range(kw):
            rows = slice(ky, ky + stride * (ho - 1) + 1, stride)
            cols = slice(kx, kx + stride * (wo - 1) + 1, stride)
            patch = ap[:, :, rows, cols]
            out += np.einsum("bchw,oc->bohw", patch, w[:, :, ky, kx])
    return out + b[None, :, None, None]


def forward_np(t: dict, x: np.ndarray) -> np.ndarray:
    a = x.astype(np.float64)
    for k, (s, p) in enumerate(PAPER_CONVS, start=1):
        w = t[f"conv{k}.weight"].astype(np.float64)
        a = np.maximum(conv2d_np(a, w, t[f"conv{k}.bias"].astype(np.float64), s, p), 0.0)
    flat = a.reshape(a.shape[0], -1)  # (C, H, W) order
    return flat @ t["fc.weight"].astype(np.float64).T + t["fc.bias"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory, tiny_cfg, tiny_arrays, tiny_mvm):
    out = tmp_path_factory.mktemp("export")
    data = TrainingData(tiny_arrays, "cnn+mvm", tiny_mvm)
    cfg = TrainConfig(mode="cnn+mvm", epochs=2, lr_step_epochs=1, progress=False)
    torch.set_num_threads(1)
    res = train(data, out, cfg, log=lambda m: None)
    return res, data


def test_folded_export_equals_eval_model(trained, tiny_arrays):
    res, data = trained
    tensors = load_file(str(res.paths.model))
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [
            rng.normal(0, 0.5, (6, 2, 8, 8)),
            tiny_arrays.measurements._a[tiny_arrays.val_indices[:6]],
        ]
    ).astype(np.float32)
    with torch.inference_mode():
        ref = res.model.eval()(torch.from_numpy(x)).double().numpy()
    got = forward_np(tensors, x)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    # BatchNorm really was folded: running statistics moved away from (0, 1).
    assert float(res.model.bn2.running_var.sub(1).abs().max()) > 1e-3


@pytest.mark.parametrize("head_batchnorm", [False, True])
def test_folding_with_random_batchnorm_statistics(head_batchnorm):
    torch.manual_seed(0)
    model = ReconstructorCNN(9, 5, head_batchnorm=head_batchnorm, seed=1)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.2, 3.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.3, 0.3)
    model.eval()
    x = np.random.default_rng(1).normal(0, 0.5, (5, 2, 9, 9)).astype(np.float32)
    with torch.inference_mode():
        ref = model(torch.from_numpy(x)).double().numpy()
    np.testing.assert_allclose(forward_np(fold_batchnorm(model), x), ref, rtol=1e-5, atol=1e-5)


def test_export_tensors_and_metadata(trained, tiny_cfg, tiny_mvm):
    res, data = trained
    with safe_open(str(res.paths.model), framework="numpy") as f:
        raw = f.metadata()
        shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    assert all(isinstance(v, str) for v in raw.values())
    want = {f"conv{k}.bias": (32,) for k in range(1, 6)}
    want.update({"conv1.weight": (32, 2, 3, 3), "conv6.weight": (4, 32, 1, 1), "conv6.bias": (4,)})
    want.update({f"conv{k}.weight": (32, 32, 3, 3) for k in range(2, 6)})
    want.update({"fc.weight": (16, 4 * 4 * 4), "fc.bias": (16,)})
    assert shapes == want

    tensors, meta = load_exported(res.paths.model)
    assert meta["mode"] == "cnn+mvm"
    assert meta["config_hash"] == tiny_cfg.hash()
    assert json.loads(meta["config"])["output_pixels"] == 8
    assert meta["input_shape"] == [2, 8, 8] and meta["num_modes"] == 16
    assert meta["eps"] == 0.01
    convs = [x for x in meta["architecture"]["layers"] if x["type"] == "conv2d"]
    assert [(c["stride"][0], c["padding"][0]) for c in convs] == PAPER_CONVS
    assert meta["mvm"]["matrix_sha256"] == tiny_mvm.identity()["matrix_sha256"]
    assert meta["mvm"]["config_hash"] == tiny_cfg.hash()
    t = meta["training"]
    assert t["epochs"] == 2 and t["best_val_loss"] == res.best_val_loss and t["train_time_s"] > 0

    cal = meta["int8_calibration"]
    names = [p["name"] for p in cal["points"]]
    assert names == ["input", "conv1", "conv2", "conv3", "conv4", "conv5", "conv6", "fc"]
    assert cal["samples"] == data.val_indices.size
    for p in cal["points"]:
        assert 0 < p["percentile"] <= p["absmax"] + 1e-12
        assert p["scale"] == pytest.approx(p["percentile"] / 127)
    assert cal["points"][0]["absmax"] <= 1.0 + 1e-6  # normalised differences


def test_onnx_export_matches(trained):
    ort = pytest.importorskip("onnxruntime")
    res, _ = trained
    tensors = load_file(str(res.paths.model))
    sess = ort.InferenceSession(str(res.paths.onnx), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(2).normal(0, 0.5, (3, 2, 8, 8)).astype(np.float32)
    got = sess.run(None, {"measurements": x})[0]
    np.testing.assert_allclose(got, forward_np(tensors, x), rtol=1e-5, atol=1e-5)
    meta = {p.key: p.value for p in __import__("onnx").load(str(res.paths.onnx)).metadata_props}
    assert meta["config_hash"] == res.exported["metadata"]["config_hash"]


def test_export_refuses_config_hash_mismatch(trained, tmp_path):
    res, data = trained
    with pytest.raises(ValueError, match="config hash mismatch"):
        export_model(res.model, data, tmp_path / "m.safetensors", eps=0.01, config_hash="0" * 16)
    # A checkpoint trained on one configuration cannot be exported against another's data.
    other = tiny_config(beta=1.0)
    mvm = load_mvm(make_mvm_matrix(other), config_hash=other.hash())
    other_data = TrainingData(make_dataset(other, n=40), "cnn+mvm", mvm)
    with pytest.raises(ValueError, match="config hash mismatch"):
        export_checkpoint(res.paths.checkpoint, other_data, tmp_path / "m.safetensors")
    assert not (tmp_path / "m.safetensors").exists()


def test_export_checkpoint_reproduces_export(trained, tmp_path):
    res, data = trained
    export_checkpoint(res.paths.checkpoint, data, tmp_path / "again.safetensors")
    a, b = load_file(str(res.paths.model)), load_file(str(tmp_path / "again.safetensors"))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
