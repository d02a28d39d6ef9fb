"""nlwfs.Reconstructor: the Rust CNN / CNN+MVM against PyTorch on a real export, raw-image
input, the closed loop, consistency checks and bad input."""

import json

import nlwfs
import numpy as np
import pytest
from nlwfs import dataset

torch = pytest.importorskip("torch")
pytest.importorskip("nlwfs_train")

from nlwfs_train.data import TrainingData  # noqa: E402
from nlwfs_train.export import export_model  # noqa: E402
from nlwfs_train.model import FoldedCNN, ReconstructorCNN  # noqa: E402
from nlwfs_train.mvm import load_mvm  # noqa: E402


@pytest.fixture(scope="module")
def cfg():
    return nlwfs.Config.preset(
        "paper",
        pupil_pixels=64,
        output_pixels=16,
        actuators_across=8,
        filter_halfwidth_lod=16,
        iterations=60,
    )


@pytest.fixture(scope="module")
def sim(cfg):
    return nlwfs.Simulator(cfg)


@pytest.fixture(scope="module")
def files(cfg, sim, tmp_path_factory):
    """A dataset, its MVM and two untrained (seeded) exports, cnn and cnn+mvm."""
    d = tmp_path_factory.mktemp("rec")
    ds = dataset.generate(cfg, 64, d / "set.zarr", seed=3, progress=False)
    mvm = nlwfs.Mvm.calibrate(sim, seed=0, n_val=200)
    mvm.save(d / "mvm.safetensors")
    out = {"dir": d, "ds": ds, "mvm": mvm}
    for mode in ("cnn", "cnn+mvm"):
        m = load_mvm(str(d / "mvm.safetensors")) if mode != "cnn" else None
        data = TrainingData(ds, mode, mvm=m)
        model = ReconstructorCNN(cfg.output_pixels, sim.num_actuators, seed=1)
        # Non-trivial BatchNorm scales and biases, so that every term of the fold is exercised,
        # drawn from a seeded generator. The scales stay in [0.5, 1.5]: scales near zero let the
        # signal die out through the six layers, and with all four head channels then below
        # zero the network is a constant (fp32 and int8 then agree exactly).
        g = torch.Generator().manual_seed(11)
        with torch.no_grad():
            for name, p in model.named_parameters():
                if name.startswith("bn") and name.endswith("weight"):
                    p.copy_(0.5 + torch.rand(p.shape, generator=g))
                elif p.ndim == 1:
                    p.copy_(0.2 * torch.rand(p.shape, generator=g) - 0.1)
        path = d / f"{mode.replace('+', '_')}.safetensors"
        export_model(model, data, path, eps=0.01, calibration_samples=16)
        # The network must depend on its input, else the int8 and threading checks are void.
        y = _torch_forward(path, _frames(sim, k=8, seed=2))
        assert np.std(y, axis=0).mean() > 0.01 * np.abs(y).mean(), "constant fixture network"
        out[mode] = path
    return out


def _torch_forward(path, x):
    from nlwfs_train.export import load_exported

    tensors, _ = load_exported(path)
    net = FoldedCNN(tensors).eval()
    with torch.no_grad():
        return net(torch.from_numpy(np.ascontiguousarray(x, np.float32))).numpy()


def _frames(sim, k=6, rms=0.5, seed=0):
    c = np.random.default_rng(seed).normal(0, rms, (k, sim.num_actuators))
    return sim.measure_batch(c, photons=1e6, seed=seed)


def test_fp32_cnn_equals_pytorch(sim, files):
    rec = nlwfs.Reconstructor.load(files["cnn"])
    assert rec.mode == "cnn" and rec.num_modes == sim.num_actuators and rec.precision == "fp32"
    s = _frames(sim)
    got = rec.reconstruct_batch(s)
    want = _torch_forward(files["cnn"], s)
    rel = np.sqrt(np.mean((got - want) ** 2) / np.mean(want**2))
    assert rel <= 1e-5, rel
    np.testing.assert_allclose(rec.reconstruct(s[2]), got[2], rtol=0, atol=0)


def test_cnn_mvm_is_mvm_plus_cnn(sim, files):
    mvm = files["mvm"]
    rec = nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=files["dir"] / "mvm.safetensors")
    assert rec.mode == "cnn+mvm" and rec.name == "CNN+MVM"
    s = _frames(sim, seed=1)
    want = mvm.reconstruct_batch(s) + _torch_forward(files["cnn+mvm"], s)
    got = rec.reconstruct_batch(s)
    rel = np.sqrt(np.mean((got - want) ** 2) / np.mean(want**2))
    assert rel <= 1e-5, rel
    only = nlwfs.Reconstructor.from_mvm(mvm)
    assert only.mode == "mvm"
    np.testing.assert_array_equal(only.reconstruct_batch(s), mvm.reconstruct_batch(s))


def test_int8_and_two_threads(sim, files):
    mvm = files["mvm"]
    s = _frames(sim, k=8, seed=2)
    fp = nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=mvm).reconstruct_batch(s)
    fp2 = nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=mvm, threads=2).reconstruct_batch(s)
    np.testing.assert_array_equal(fp, fp2)
    q = nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=mvm, precision="int8")
    assert q.precision == "int8"
    qa = q.reconstruct_batch(s)
    q2 = nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=mvm, precision="int8", threads=2)
    np.testing.assert_array_equal(qa, q2.reconstruct_batch(s))
    nl = fp - mvm.reconstruct_batch(s)  # the CNN term, where the int8 error lives
    rel = np.sqrt(np.mean((qa - fp) ** 2) / np.mean(nl**2))
    assert 0 < rel < 0.1, rel


def test_factored_mvm_in_the_reconstructor(sim, files):
    mvm = files["mvm"]
    fm = nlwfs.Mvm.load(files["dir"] / "mvm.safetensors", precision="int16-factored")
    s = _frames(sim, k=6, seed=3)
    fp = nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=mvm).reconstruct_batch(s)
    cnn_term = fp - mvm.reconstruct_batch(s)
    # One thread: the factored MVM itself, plus the CNN.
    one = nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=fm).reconstruct_batch(s)
    np.testing.assert_allclose(one, fm.reconstruct_batch(s) + cnn_term, rtol=0, atol=1e-5)
    # Two threads: the same factored MVM on a worker thread, overlapped with the CNN.
    two = nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=fm, threads=2).reconstruct_batch(s)
    np.testing.assert_array_equal(one, two)
    assert 0 < np.linalg.norm(one - fp) / np.linalg.norm(fp) <= 1e-3


def test_raw_pupil_images_give_the_same_estimate(cfg, sim, files):
    rec = nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=files["mvm"])
    c = np.random.default_rng(4).normal(0, 0.3, sim.num_actuators)
    images = sim.pupil_images(sim.dm_phase(c)).astype(np.float32) * 1e6  # photon-like scale
    s = sim.measure(c)
    a = rec.reconstruct(images)
    b = rec.reconstruct(s)
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * np.abs(b).max())


def test_usable_as_the_closed_loop_reconstructor(cfg, files):
    mvm = files["mvm"]
    rec = nlwfs.Reconstructor.from_mvm(mvm)
    a = nlwfs.closed_loop(cfg, rec, runs=2, seed=5, progress=False)
    b = nlwfs.closed_loop(cfg, mvm, runs=2, seed=5, progress=False)
    np.testing.assert_array_equal(a.strehl, b.strehl)
    both = nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=mvm)
    r = nlwfs.closed_loop(cfg, both, runs=2, seed=5, progress=False)
    assert r.strehl.shape == (2, cfg.iterations) and np.all(np.isfinite(r.strehl))
    assert r.reconstructor == "CNN+MVM"
    # Deterministic: same seed, same trace.
    r2 = nlwfs.closed_loop(cfg, both, runs=2, seed=5, progress=False)
    np.testing.assert_array_equal(r.strehl, r2.strehl)


def test_mismatches_are_refused(cfg, sim, files, tmp_path):
    with pytest.raises(ValueError, match="cnn\\+mvm model"):
        nlwfs.Reconstructor.load(files["cnn+mvm"])
    other = nlwfs.Mvm.from_interaction_matrix(
        files["mvm"].interaction_matrix, files["mvm"].alpha * 10, files["mvm"].config
    )
    with pytest.raises(ValueError, match="not the one the model was trained with"):
        nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=other)
    nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=other, check_mvm=False)
    # An MVM of another system (different config hash).
    cfg2 = cfg.replace(photons=1e4)
    m2 = nlwfs.Mvm.from_interaction_matrix(files["mvm"].interaction_matrix, 1.0, cfg2)
    with pytest.raises(ValueError, match="config hash"):
        nlwfs.Reconstructor.load(files["cnn+mvm"], mvm=m2)
    # The loop refuses a reconstructor made for another sensor.
    rec = nlwfs.Reconstructor.load(files["cnn"])
    with pytest.raises(ValueError, match="another sensor"):
        nlwfs.closed_loop(cfg.replace(beta=1.0), rec, runs=1, progress=False)


def test_bad_files_and_input(sim, files, tmp_path):
    with pytest.raises(FileNotFoundError):
        nlwfs.Reconstructor.load(tmp_path / "missing.safetensors")
    raw = files["cnn"].read_bytes()
    (tmp_path / "trunc.safetensors").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError):
        nlwfs.Reconstructor.load(tmp_path / "trunc.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"\xff" * 64)
    with pytest.raises(ValueError):
        nlwfs.Reconstructor.load(tmp_path / "junk.safetensors")
    with pytest.raises(ValueError, match="precision"):
        nlwfs.Reconstructor.load(files["cnn"], precision="fp16")
    with pytest.raises(ValueError, match="threads"):
        nlwfs.Reconstructor.load(files["cnn"], threads=3)
    rec = nlwfs.Reconstructor.load(files["cnn"])
    n = sim.config.output_pixels
    with pytest.raises(ValueError, match="frames"):
        rec.reconstruct(np.zeros((3, n, n), np.float32))
    with pytest.raises(ValueError, match="frames"):
        rec.reconstruct_batch(np.zeros((2, n, n), np.float32))
    bad = np.zeros((2, n, n), np.float32)
    bad[0, 3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        rec.reconstruct(bad)
    meta = rec.metadata
    assert meta["format"] == "nlwfs-cnn/1" and json.loads(meta["input_shape"]) == [2, n, n]


def test_highorder_screens_match_the_fitting_error_theory(cfg):
    """Variance of the DM-unfittable screen vs Rigaut's square-cut-off fitting error,
    0.232 (d / r0)^(5/3) rad^2 (infinite outer scale; ours is 40 m, which barely matters at
    these frequencies); reproducible; fraction honoured."""
    c = nlwfs.Config.preset("quick")
    r0 = 0.15
    r0s, ph = dataset.highorder_phase(
        c, np.arange(60), 7, {"fraction": 1.0, "r0_range_m": [r0, r0]}
    )
    mask = nlwfs.Simulator(c).pupil_mask
    var = np.mean([p[mask].var() for p in ph])
    r0_sense = r0 * (c.wavelength_m / c.r0_wavelength_m) ** 1.2
    theory = 0.232 * (c.actuator_pitch_m / r0_sense) ** (5 / 3)
    assert abs(var / theory - 1) < 0.1, (var, theory)
    assert np.all(ph[:, ~mask] == 0)
    # What is left is out of the DM's reach: its least-squares DM fit removes nothing.
    sim = nlwfs.Simulator(c)
    f = np.stack([sim.dm_phase(e)[mask] for e in np.eye(sim.num_actuators)], 1)
    fit = f @ np.linalg.lstsq(f, ph[0][mask], rcond=None)[0]
    assert np.var(ph[0][mask] - fit) > (1 - 1e-6) * np.var(ph[0][mask])
    r0b, phb = dataset.highorder_phase(
        c, np.arange(50, 60), 7, {"fraction": 1.0, "r0_range_m": [r0, r0]}
    )
    np.testing.assert_array_equal(phb, ph[50:])
    r0h, _ = dataset.highorder_phase(
        c, np.arange(400), 1, {"fraction": 0.25, "r0_range_m": [0.05, 0.5]}
    )
    assert 0.18 < np.mean(r0h > 0) < 0.32
    assert r0h[r0h > 0].min() >= 0.05 and r0h.max() <= 0.5
    with pytest.raises(ValueError):
        dataset.check_highorder({"fraction": 0})
    with pytest.raises(ValueError):
        dataset.check_highorder({"fraction": 0.5, "r0_range_m": [0.3, 0.1]})


def test_dataset_with_highorder_is_recorded_and_deterministic(cfg, tmp_path):
    ho = {"fraction": 0.5, "r0_range_m": [0.1, 0.3]}
    a = dataset.generate(cfg, 24, tmp_path / "a.zarr", seed=2, highorder=ho, progress=False)
    b = dataset.generate(
        cfg, 24, tmp_path / "b.zarr", seed=2, highorder=ho, chunk_size=5, progress=False
    )
    plain = dataset.generate(cfg, 24, tmp_path / "c.zarr", seed=2, progress=False)
    assert a.metadata["highorder"] == ho and plain.metadata["highorder"] is None
    np.testing.assert_array_equal(a.measurements[:], b.measurements[:])
    np.testing.assert_array_equal(a.coefficients[:], plain.coefficients[:])
    r0s, _ = dataset.highorder_phase(cfg, np.arange(24), 2, ho)
    differs = np.any(a.measurements[:] != plain.measurements[:], axis=(1, 2, 3))
    np.testing.assert_array_equal(differs, r0s > 0)
    with pytest.raises(ValueError, match="highorder"):
        dataset.generate(cfg, 24, tmp_path / "c.zarr", seed=2, highorder=ho, resume=True)


@pytest.mark.parametrize("bad", ['"[1]"', "[1]", "not json", '{"matrix_sha256": 5}'])
def test_malformed_mvm_metadata_is_a_clear_error(files, tmp_path, bad):
    """Issue #27, item 12: a cnn+mvm model whose 'mvm' metadata is not a JSON object gave an
    AttributeError from Reconstructor.load; now a ValueError that names the file and entry."""
    from safetensors import safe_open
    from safetensors.numpy import load_file, save_file

    src = files["cnn+mvm"]
    with safe_open(str(src), framework="numpy") as f:
        meta = dict(f.metadata())
    meta["mvm"] = json.loads(bad) if bad.startswith('"') else bad
    if not isinstance(meta["mvm"], str):
        meta["mvm"] = json.dumps(meta["mvm"])
    p = tmp_path / "bad.safetensors"
    save_file(load_file(str(src)), str(p), meta)
    with pytest.raises(ValueError, match="metadata 'mvm"):
        nlwfs.Reconstructor.load(p, mvm=files["mvm"])
    # check_mvm=False does not read the entry at all
    nlwfs.Reconstructor.load(p, mvm=files["mvm"], check_mvm=False)


def test_overflowing_input_is_an_error(files, sim):
    """Issue #27, item 14: reconstruct(np.full(..., 3e38)) returned NaN/inf without an error."""
    n = sim.config.output_pixels
    for mode in ("cnn", "cnn+mvm"):
        rec = nlwfs.Reconstructor.load(files[mode], mvm=files["mvm"])
        assert np.isfinite(rec.reconstruct(np.zeros((2, n, n), np.float32))).all()
        with pytest.raises(ValueError, match="normalised differences up to 3e"):
            rec.reconstruct(np.full((2, n, n), 3e38, np.float32))
        with pytest.raises(ValueError, match="normalised differences up to 3e"):
            rec.reconstruct_batch(np.full((3, 2, n, n), 3e38, np.float32))
        # raw pupil images that overflow: the outputs are checked
        out = rec.reconstruct(np.full((4, n, n), 3e38, np.float32))
        assert np.isfinite(out).all()  # normalised to differences first: no overflow
