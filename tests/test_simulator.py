"""Python API of the simulator: shapes, contract, physics checks, bad input."""

import nlwfs
import numpy as np
import pytest


@pytest.fixture(scope="module")
def paper():
    return nlwfs.Simulator(nlwfs.Config.preset("paper"))


@pytest.fixture(scope="module")
def small():
    cfg = nlwfs.Config.preset(
        "paper", pupil_pixels=64, output_pixels=16, actuators_across=8, filter_halfwidth_lod=16
    )
    return nlwfs.Simulator(cfg)


def test_paper_contract(paper):
    assert paper.num_actuators == 848
    assert paper.num_measurements == 6456
    assert paper.pupil_mask.shape == (256, 256) and paper.pupil_mask.dtype == bool
    assert paper.pupil_mask.sum() == 51_468
    assert paper.valid_mask.shape == (64, 64) and paper.valid_mask.sum() == 3_228
    c = np.zeros(848)
    ph = paper.dm_phase(c)
    assert ph.shape == (256, 256) and ph.dtype == np.float64
    img = paper.pupil_images(ph)
    assert img.shape == (4, 64, 64) and img.dtype == np.float64
    m = paper.measure_phase(ph)
    assert m.shape == (2, 64, 64) and m.dtype == np.float32
    assert np.abs(m).max() < 1e-6
    b = paper.measure_batch(np.zeros((3, 848)))
    assert b.shape == (3, 2, 64, 64) and b.dtype == np.float32


def test_quick_preset_sizes():
    s = nlwfs.Simulator(nlwfs.Config.preset("quick"))
    assert s.num_actuators == 216
    assert s.pupil_mask.shape == (128, 128)


def test_measure_equals_measure_phase_of_dm_phase(small):
    rng = np.random.default_rng(1)
    c = rng.normal(0, 0.3, small.num_actuators)
    a = small.measure(c)
    b = small.measure_phase(small.dm_phase(c))
    np.testing.assert_allclose(a, b, atol=2e-6)


def test_dm_phase_is_sum_of_influence_functions(small):
    n = small.num_actuators
    rng = np.random.default_rng(2)
    c = rng.normal(0, 1, n)
    eye = np.eye(n)
    basis = np.stack([small.dm_phase(eye[i]) for i in range(n)])
    np.testing.assert_allclose(small.dm_phase(c), np.tensordot(c, basis, 1), atol=1e-5)


def test_pupil_images_conserve_light(paper):
    img = paper.pupil_images(np.zeros((256, 256)))
    # Focal square holds ~99.7 % of the light; sampling on D x D loses a few per cent more.
    assert 0.95 < img.sum() < 1.0
    np.testing.assert_allclose(img[0].sum() + img[1].sum(), img[2].sum() + img[3].sum(), rtol=1e-5)


def test_tilt_sign(paper):
    n = 256
    x = (np.arange(n) + 0.5) / n - 0.5  # in units of D
    X, Y = np.meshgrid(x, x)
    m = paper.measure_phase(8.0 * X)  # +8 rad across the pupil in x
    v = paper.to_vector(m)
    nv = v.size // 2
    assert v[:nv].mean() > 0.01
    assert abs(v[nv:].mean()) < 1e-3 * v[:nv].mean()
    m = paper.measure_phase(-8.0 * Y)
    v = paper.to_vector(m)
    assert v[nv:].mean() < -0.01


def test_noise_is_seeded(small):
    c = np.full(small.num_actuators, 0.1)
    a = small.measure(c, photons=1e5, seed=3)
    b = small.measure(c, photons=1e5, seed=3)
    d = small.measure(c, photons=1e5, seed=4)
    assert a.tobytes() == b.tobytes()
    assert not np.array_equal(a, d)
    clean = small.measure(c)
    assert 0 < np.abs(a - clean).max() < 0.5


def test_batch_split_gives_same_bytes(small):
    rng = np.random.default_rng(5)
    c = rng.normal(0, 0.2, (10, small.num_actuators))
    full = small.measure_batch(c, photons=1e6, seed=9)
    part = small.measure_batch(c[4:], photons=1e6, seed=9, first_index=4)
    assert full[4:].tobytes() == part.tobytes()


def test_measure_is_sample_zero_of_a_batch(small):
    # `measure` runs on the calling thread with the simulator's workspace; it must give the
    # bytes of sample 0 of `measure_batch` (noise stream 0 of the seed), noisy or not.
    rng = np.random.default_rng(8)
    c = rng.normal(0, 0.3, (3, small.num_actuators))
    batch = small.measure_batch(c, photons=1e5, seed=12)
    assert small.measure(c[0], photons=1e5, seed=12).tobytes() == batch[0].tobytes()
    assert small.measure(c[1]).tobytes() == small.measure_batch(c[1:2])[0].tobytes()


def test_float64_phase_is_converted_in_rust(small):
    # A float64 phase goes to Rust as is and is rounded to float32 there: the same bytes as a
    # float32 phase, noisy or not; non-finite values (also float64 beyond the float32 range)
    # still raise ValueError naming `phase`; a wrong shape names the expected one.
    n = small.config.pupil_pixels
    ph = np.random.default_rng(9).normal(0, 0.7, (n, n))
    for kw in ({}, {"photons": 1e5, "seed": 2}):
        want = small.measure_phase(ph.astype(np.float32), **kw)
        assert small.measure_phase(ph, **kw).tobytes() == want.tobytes()
    clean = small.measure_phase(ph.astype(np.float32)).tobytes()
    assert small.measure_phase(np.asfortranarray(ph)).tobytes() == clean
    for bad in (np.nan, np.inf, 1e300):
        p = ph.copy()
        p[n // 2, n // 2] = bad
        with pytest.raises(ValueError, match="phase"):
            small.measure_phase(p)
    with pytest.raises(ValueError, match=rf"\({n}, {n}\)"):
        small.measure_phase(np.zeros((n, n + 1)))


def test_vector_map_round_trip(small):
    rng = np.random.default_rng(6)
    m = small.measure(rng.normal(0, 0.5, small.num_actuators))
    v = small.to_vector(m)
    assert v.shape == (small.num_measurements,)
    np.testing.assert_array_equal(small.to_map(v), m)


@pytest.mark.parametrize(
    "call",
    [
        lambda s: s.dm_phase(np.zeros(5)),
        lambda s: s.dm_phase(np.full(s.num_actuators, np.nan)),
        lambda s: s.pupil_images(np.zeros((10, 10))),
        lambda s: s.measure_phase(np.zeros((64, 64)), photons=-1),
        lambda s: s.measure_phase(np.zeros((64, 64)), photons=10, seed=-1),
        lambda s: s.measure_batch(np.zeros(s.num_actuators)),
        lambda s: s.measure_batch(np.zeros((2, 3))),
        lambda s: s.dm_phase(np.array(["a"] * s.num_actuators)),
    ],
)
def test_bad_input_raises_value_error(small, call):
    with pytest.raises(ValueError):
        call(small)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_phase_is_refused_by_name(small, bad):
    ph = np.zeros((64, 64))
    ph[3, 7] = bad
    for call in (small.measure_phase, small.pupil_images):
        with pytest.raises(ValueError, match="phase"):
            call(ph)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_phases_beyond_the_kernel_range_are_refused(small, dtype):
    """#27 item 2: a constant 5e7 rad phase once gave 4.8x the input light, 1e10 NaN, 1e20
    zeros; beyond +-4096 rad (the sine/cosine kernel's accurate range) the sensor refuses."""
    for value in (5e7, 1e10, 1e20, -5000.0):
        ph = np.zeros((64, 64), dtype)
        ph[10:20, 10:20] = value
        for call in (small.measure_phase, small.pupil_images):
            with pytest.raises(ValueError, match=r"4096 rad"):
                call(ph)
    # Up to the limit the light is conserved (a constant phase is a piston: no effect).
    ph = np.full((64, 64), 4000.0, dtype)
    images = small.pupil_images(ph)
    assert images.sum() == pytest.approx(small.pupil_images(np.zeros((64, 64))).sum(), rel=1e-4)
    np.testing.assert_allclose(
        small.measure_phase(ph), small.measure_phase(np.zeros((64, 64))), atol=2e-3
    )


def test_error_messages_name_the_problem(small):
    with pytest.raises(ValueError, match=r"shape \(64, 64\)"):
        small.pupil_images(np.zeros((10, 10)))


def test_bad_type_for_config():
    with pytest.raises(ValueError):
        nlwfs.Simulator({"beta": 0})


def test_one_rule_for_integer_arguments():
    """Issue #27, item 19: first_index=1.5 ran as 1, '3' was accepted, 2**64 - 1 wrapped so that
    row 1 reused noise stream 0; calibrate(seed=1.7) and n_val=2.5 were truncated. Now: an int or
    numpy integer in range, else a ValueError naming the argument."""
    cfg = nlwfs.Config.preset(
        "quick", pupil_pixels=32, output_pixels=8, actuators_across=4, filter_halfwidth_lod=8
    )
    sim = nlwfs.Simulator(cfg)
    c = np.zeros((2, sim.num_actuators), np.float32)
    a = sim.measure_batch(c, photons=1e4, seed=np.int64(3), first_index=np.uint8(5))
    b = sim.measure_batch(c, photons=1e4, seed=3, first_index=5)
    assert a.tobytes() == b.tobytes()
    for bad in (1.5, "3", True, -1, 2**64 - 1):
        with pytest.raises(ValueError, match="first_index"):
            sim.measure_batch(c, photons=1e4, seed=0, first_index=bad)
    sim.measure_batch(c[:1], photons=1e4, seed=0, first_index=2**64 - 1)  # one row: no wrap
    for bad in (1.0, "1", 2**64, -1):
        with pytest.raises(ValueError, match="seed"):
            sim.measure(c[0], photons=1e4, seed=bad)
    for kw, name in (
        ({"seed": 1.7}, "seed"),
        ({"n_val": 2.5}, "n_val"),
        ({"n_val": 2**62}, "n_val"),
        ({"n_val": 0}, "n_val"),
    ):
        with pytest.raises(ValueError, match=name):
            nlwfs.Mvm.calibrate(sim, **kw)


def test_photons_per_call_are_bounded():
    """Issue #27, item 10: photons >= 3.4e38 gave all-zero measurements with no error."""
    cfg = nlwfs.Config.preset(
        "quick", pupil_pixels=32, output_pixels=8, actuators_across=4, filter_halfwidth_lod=8
    )
    sim = nlwfs.Simulator(cfg)
    c = np.zeros(sim.num_actuators, np.float32)
    assert np.isfinite(sim.measure(c, photons=1e18, seed=0)).all()
    for bad in (3.4e38, float("inf"), 0.0, -1.0):
        with pytest.raises(ValueError, match="photons"):
            sim.measure(c, photons=bad, seed=0)
        with pytest.raises(ValueError, match="photons"):
            nlwfs.Mvm.calibrate(sim, photons=bad)
