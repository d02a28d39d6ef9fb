"""nlwfs.Mvm: calibration, reconstruction, persistence, reduced precision, bad input."""

import os
import stat

import nlwfs
import numpy as np
import pytest


@pytest.fixture(scope="module")
def cfg():
    return nlwfs.Config.preset(
        "paper", pupil_pixels=64, output_pixels=16, actuators_across=8, filter_halfwidth_lod=16
    )


@pytest.fixture(scope="module")
def sim(cfg):
    return nlwfs.Simulator(cfg)


@pytest.fixture(scope="module")
def mvm(sim):
    return nlwfs.Mvm.calibrate(sim, seed=0, n_val=300)


def test_calibration_contract(sim, mvm):
    assert mvm.matrix.shape == (sim.num_actuators, sim.num_measurements)
    assert mvm.matrix.dtype == np.float32
    assert mvm.interaction_matrix.shape == (sim.num_measurements, sim.num_actuators)
    alphas, mse = mvm.sweep
    assert (
        len(alphas) == 20 and alphas[0] == pytest.approx(1e-5) and alphas[-1] == pytest.approx(1e5)
    )
    assert mvm.alpha == pytest.approx(alphas[np.argmin(mse)])


def test_matrix_is_the_tikhonov_inverse(mvm):
    a = mvm.interaction_matrix
    r = np.linalg.solve(a.T @ a + mvm.alpha * np.eye(a.shape[1]), a.T)
    np.testing.assert_allclose(mvm.matrix, r, rtol=1e-3, atol=1e-4 * np.abs(r).max())


def test_interaction_matrix_is_the_push_pull_response(sim, mvm):
    i = sim.num_actuators // 2
    e = np.zeros(sim.num_actuators)
    e[i] = 0.3
    col = (sim.to_vector(sim.measure(e)) - sim.to_vector(sim.measure(-e))) / 0.6
    np.testing.assert_allclose(mvm.interaction_matrix[:, i], col, atol=1e-5)


def test_reconstruct_map_vector_and_batch_agree(sim, mvm):
    rng = np.random.default_rng(3)
    c = rng.normal(0, 0.05, (4, sim.num_actuators))
    maps = sim.measure_batch(c)
    vecs = sim.to_vector(maps)
    b = mvm.reconstruct_batch(maps)
    np.testing.assert_allclose(b, mvm.reconstruct_batch(vecs), atol=1e-6)
    np.testing.assert_allclose(b[1], mvm.reconstruct(maps[1]), atol=1e-6)
    np.testing.assert_allclose(b[1], mvm.matrix @ vecs[1], rtol=1e-4, atol=1e-5)


def test_linear_regime_phase_is_recovered(sim, mvm):
    # In phase space (the coefficients of near-invisible waffle modes do not matter).
    rng = np.random.default_rng(4)
    c = rng.normal(0, 0.05, sim.num_actuators)
    c_hat = mvm.reconstruct(sim.measure(c))
    m = sim.pupil_mask
    err = sim.dm_phase(c - c_hat)[m]
    ph = sim.dm_phase(c)[m]
    # The sensor is blind to piston: compare piston-removed phases.
    assert (err - err.mean()).std() < 0.2 * (ph - ph.mean()).std()


def test_save_load_round_trip_and_refusal(tmp_path, cfg, mvm):
    p = tmp_path / "mvm.safetensors"
    mvm.save(p)
    back = nlwfs.Mvm.load(p, config=cfg)
    assert back.matrix.tobytes() == mvm.matrix.tobytes()
    assert back.alpha == mvm.alpha
    assert nlwfs.Mvm.load(p).config.core_json() == cfg.core_json()
    with pytest.raises(ValueError, match="beta"):
        nlwfs.Mvm.load(p, config=cfg.replace(beta=1.0))
    with pytest.raises(FileNotFoundError):
        nlwfs.Mvm.load(tmp_path / "missing.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(p.read_bytes()[:1000])
    with pytest.raises(ValueError):
        nlwfs.Mvm.load(bad)


def test_int16_within_budget(tmp_path, sim, mvm):
    p = tmp_path / "mvm.safetensors"
    mvm.save(p)
    i16 = nlwfs.Mvm.load(p, precision="int16")
    assert i16.precision == "int16"
    rng = np.random.default_rng(5)
    s = sim.to_vector(
        sim.measure_batch(rng.normal(0, 0.1, (16, sim.num_actuators)), photons=1e6, seed=1)
    )
    a, b = mvm.reconstruct_batch(s), i16.reconstruct_batch(s)
    assert np.linalg.norm(a - b) / np.linalg.norm(a) <= 1e-3
    with pytest.raises(ValueError):
        nlwfs.Mvm.load(p, precision="int4")


def test_int16_factored_within_budget_and_same_loop(tmp_path, cfg, sim, mvm):
    p = tmp_path / "mvm.safetensors"
    mvm.save(p)
    f = nlwfs.Mvm.load(p, precision="int16-factored")
    assert f.precision == "int16-factored" and f.threads == 1
    rng = np.random.default_rng(6)
    s = sim.to_vector(
        sim.measure_batch(rng.normal(0, 0.3, (16, sim.num_actuators)), photons=1e6, seed=2)
    )
    a, b = mvm.reconstruct_batch(s), f.reconstruct_batch(s)
    e = np.linalg.norm(a - b) / np.linalg.norm(a)
    assert 0 < e <= 1e-3
    # The factored form is G^-1 A^T s: check against that, independently of R.
    ia = mvm.interaction_matrix
    g = ia.T @ ia + mvm.alpha * np.eye(ia.shape[1])
    direct = np.linalg.solve(g, ia.T @ s.T.astype(np.float64)).T
    assert np.linalg.norm(b - direct) / np.linalg.norm(direct) <= 1e-3
    with pytest.raises(ValueError, match="one thread"):
        nlwfs.Mvm.load(p, precision="int16-factored", threads=2)
    c = cfg.replace(iterations=80, r0_m=0.15, wind_ms=5.0)
    s32 = nlwfs.closed_loop(c, mvm, runs=2, seed=4, progress=False).strehl
    sf = nlwfs.closed_loop(c, f, runs=2, seed=4, progress=False).strehl
    assert np.abs(s32[:, -40:].mean(1) - sf[:, -40:].mean(1)).max() < 0.005


def test_from_interaction_matrix_at_each_precision(cfg, sim, mvm):
    # Another alpha from the same A (what the alpha sweeps of `nlwfs reproduce` do), applied
    # dense in fp32 and factored: both against the Tikhonov solve in float64.
    ia, alpha = mvm.interaction_matrix, mvm.alpha * 3.0
    rng = np.random.default_rng(8)
    s = sim.to_vector(
        sim.measure_batch(rng.normal(0, 0.3, (8, sim.num_actuators)), photons=1e6, seed=3)
    )
    g = ia.T.astype(np.float64) @ ia + alpha * np.eye(ia.shape[1])
    direct = np.linalg.solve(g, ia.T @ s.T.astype(np.float64)).T
    for prec, tol in (("fp32", 1e-5), ("int16-factored", 1e-3)):
        m = nlwfs.Mvm.from_interaction_matrix(ia, alpha, cfg, precision=prec)
        assert m.precision == prec and m.alpha == pytest.approx(alpha)
        got = m.reconstruct_batch(s)
        assert np.linalg.norm(got - direct) / np.linalg.norm(direct) <= tol, prec
    with pytest.raises(ValueError, match="precision"):
        nlwfs.Mvm.from_interaction_matrix(ia, alpha, cfg, precision="int4")
    # Issue #27, item 4: a matrix of another system's shape was accepted (reconstruct_batch of
    # 3 maps then returned 6 rows); now refused, naming both shapes.
    for bad in (ia[:-4], ia[:, :-1], np.vstack([ia, ia])):
        with pytest.raises(ValueError, match=f"{bad.shape[0]} x {bad.shape[1]}, but config"):
            nlwfs.Mvm.from_interaction_matrix(bad, alpha, cfg)


def test_bad_input(sim, mvm):
    with pytest.raises(ValueError):
        mvm.reconstruct(np.zeros(7))
    v = np.zeros(sim.num_measurements)
    v[3] = np.nan
    with pytest.raises(ValueError):
        mvm.reconstruct(v)
    with pytest.raises(ValueError):
        mvm.reconstruct_batch(np.zeros((2, 5)))
    with pytest.raises(ValueError):
        nlwfs.Mvm.calibrate(sim, n_val=0)
    with pytest.raises(ValueError):
        nlwfs.Mvm.calibrate(sim, photons=-1)


def test_mvm_for_another_sensor_is_refused_in_the_loop(cfg, mvm):
    with pytest.raises(ValueError, match="sensor"):
        nlwfs.closed_loop(cfg.replace(beta=1.0), mvm, runs=1, progress=False)


def test_mvm_closes_the_loop(cfg, mvm):
    c = cfg.replace(iterations=60, r0_m=0.2, wind_ms=5.0)
    closed = nlwfs.closed_loop(c, mvm, runs=2, seed=2, progress=False)
    assert closed.strehl[:, -20:].mean() > 3 * closed.strehl[:, 0].mean()


def _tiny_mvm_file(tmp_path):
    cfg = nlwfs.Config.preset(
        "quick", pupil_pixels=32, output_pixels=8, actuators_across=4, filter_halfwidth_lod=8
    )
    m = nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=0, n_val=50)
    p = tmp_path / "m.safetensors"
    m.save(p)
    return m, p


def test_load_refuses_a_config_that_contradicts_the_matrix(tmp_path):
    """Issue #27, item 17: a file whose stored config contradicts its matrix shapes loaded."""
    import json

    from safetensors import safe_open
    from safetensors.numpy import load_file, save_file

    _, p = _tiny_mvm_file(tmp_path)
    with safe_open(str(p), framework="numpy") as f:
        meta = dict(f.metadata())
    cfg = json.loads(meta["config"])
    cfg["actuators_across"] = 6  # another DM: more actuators than the matrix has columns
    meta["config"] = json.dumps(cfg)
    bad = tmp_path / "bad.safetensors"
    save_file(load_file(str(p)), str(bad), meta)
    with pytest.raises(ValueError, match="inconsistent"):
        nlwfs.Mvm.load(bad)


def test_load_refuses_non_regular_and_oversized_files(tmp_path):
    """Issue #27, item 13: no size cap (a 20 GB sparse file or /dev/zero was read until memory
    ran out)."""
    big = tmp_path / "big.safetensors"
    with open(big, "wb") as f:
        f.truncate(3 << 30)  # sparse: no disk used
    with pytest.raises(ValueError, match="GiB"):
        nlwfs.Mvm.load(big)
    with pytest.raises(ValueError, match="not a regular file"):
        nlwfs.Mvm.load("/dev/zero")


def test_save_refuses_links_and_special_files(tmp_path):
    """Issue #27, item 9: save replaced whatever was at the path (a symlink became a file, a
    FIFO was destroyed)."""
    m, p = _tiny_mvm_file(tmp_path)
    link = tmp_path / "link.safetensors"
    link.symlink_to(p)
    with pytest.raises(ValueError, match="symbolic link"):
        m.save(link)
    assert link.is_symlink()
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="not a regular file"):
        m.save(fifo)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    (tmp_path / "dir").mkdir()
    with pytest.raises(ValueError, match="not a regular file"):
        m.save(tmp_path / "dir")
    m.save(p)  # a regular file is replaced
    assert nlwfs.Mvm.load(p).alpha == pytest.approx(m.alpha)


def test_reconstruct_from_several_threads(tmp_path):
    """Issue #27, item 5: 29-74 % of calls from 4 threads raised 'called concurrently on one
    FastMvm'; now every call succeeds with the single-thread result."""
    from concurrent.futures import ThreadPoolExecutor

    # The quick preset's size: big enough for calls to overlap (without the lock, 307 of 800
    # calls failed in one run; the tiny test system's calls are too short to collide).
    m = nlwfs.Mvm.calibrate(nlwfs.Simulator(nlwfs.Config.preset("quick")), seed=0, n_val=50)
    p = tmp_path / "q.safetensors"
    m.save(p)
    for mvm in (m, nlwfs.Mvm.load(p, precision="int16-factored")):
        rng = np.random.default_rng(0)
        s = rng.normal(0, 0.1, (64, mvm.num_measurements)).astype(np.float32)
        want = [mvm.reconstruct(x) for x in s]

        def work(k, mvm=mvm, s=s):
            return [mvm.reconstruct(s[(k + i) % 64]) for i in range(200)]

        with ThreadPoolExecutor(4) as pool:
            for k, got in enumerate(pool.map(work, range(4))):
                for i, g in enumerate(got):
                    np.testing.assert_array_equal(g, want[(k + i) % 64])
