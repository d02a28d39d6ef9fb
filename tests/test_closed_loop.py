"""Closed loop from Python: contract, determinism, reconstructor plumbing, bad input."""

import nlwfs
import numpy as np
import pytest


@pytest.fixture(scope="module")
def cfg():
    return nlwfs.Config.preset(
        "paper",
        pupil_pixels=64,
        output_pixels=16,
        actuators_across=8,
        filter_halfwidth_lod=16,
        iterations=40,
        r0_m=0.2,
        wind_ms=5.0,
    )


def test_oracle_result_shapes_and_summary(cfg):
    r = nlwfs.closed_loop(cfg, "oracle", runs=3, seed=1, progress=False)
    assert r.strehl.shape == (3, 40) and r.strehl.dtype == np.float32
    assert r.residual_rms.shape == (3, 40)
    assert r.clipped.shape == (3,)
    s = r.summary(last=20)
    per_run = r.strehl[:, -20:].mean(axis=1) * 100
    assert s["strehl_mean_pct"] == pytest.approx(per_run.mean(), rel=1e-6)
    assert s["strehl_std_pct"] == pytest.approx(per_run.std(ddof=1), rel=1e-6)
    # The loop closes: the end is much better than the start.
    assert r.strehl[:, -10:].mean() > 3 * r.strehl[:, 0].mean()
    assert np.all((r.strehl > 0) & (r.strehl <= 1))


def test_same_seed_same_trace_any_batching(cfg):
    a = nlwfs.closed_loop(cfg, "oracle", runs=3, seed=7, progress=False)
    b = nlwfs.closed_loop(cfg, "oracle", runs=3, seed=7, progress=False)
    assert a.strehl.tobytes() == b.strehl.tobytes()
    c = nlwfs.closed_loop(cfg, "oracle", runs=3, seed=8, progress=False)
    assert not np.array_equal(a.strehl, c.strehl)


def test_python_callable_zero_is_open_loop(cfg):
    sim = nlwfs.Simulator(cfg)
    seen = []

    def zero(meas):
        seen.append(meas.shape)
        return np.zeros(sim.num_actuators)

    r = nlwfs.closed_loop(cfg.replace(iterations=5), zero, runs=1, progress=False)
    assert seen == [(2, 16, 16)] * 5
    # Open loop: the residual is the atmosphere, whose RMS is far above the corrected one.
    o = nlwfs.closed_loop(cfg.replace(iterations=5), "oracle", runs=1, progress=False)
    assert r.residual_rms[0, -1] > 2 * o.residual_rms[0, -1]


def test_nan_from_python_reconstructor_is_a_clear_error(cfg):
    sim = nlwfs.Simulator(cfg)
    with pytest.raises(ValueError, match="non-finite"):
        nlwfs.closed_loop(cfg, lambda m: np.full(sim.num_actuators, np.nan), runs=1, progress=False)
    with pytest.raises(ValueError, match="coefficients"):
        nlwfs.closed_loop(cfg, lambda m: np.zeros(3), runs=1, progress=False)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"r0_m": 0.0},
        {"r0_m": -0.1},
        {"wind_ms": -1.0},
        {"gain": 0.0},
        {"gain": 2.0},
    ],
)
def test_bad_loop_config(cfg, kwargs):
    with pytest.raises(ValueError):
        nlwfs.closed_loop(cfg.replace(**kwargs), "oracle", runs=1, progress=False)


def test_bad_arguments(cfg):
    with pytest.raises(ValueError):
        nlwfs.closed_loop(cfg, "nope", runs=1, progress=False)
    with pytest.raises(ValueError):
        nlwfs.closed_loop(cfg, "oracle", runs=0, progress=False)
    with pytest.raises(ValueError):
        nlwfs.closed_loop(cfg, "oracle", runs=1, photons=-5, progress=False)


def test_summary_refuses_a_window_that_is_not_positive():
    """Issue #27, item 18: last=0 or a negative last silently averaged the wrong iterations."""
    from nlwfs.closed_loop import LoopResult

    r = LoopResult(
        config=nlwfs.Config.preset("quick"),
        reconstructor="test",
        seed=0,
        photons=None,
        strehl=np.full((2, 10), 0.5, np.float32),
        residual_rms=np.ones((2, 10), np.float32),
        clipped=np.zeros(2, np.int64),
    )
    assert r.summary(last=3)["strehl_mean_pct"] == 50.0
    assert r.summary(last=50)["last"] == 10.0
    for bad in (0, -5, 2.5, True):
        with pytest.raises(ValueError, match="last must be a positive integer"):
            r.summary(last=bad)


@pytest.mark.parametrize("exc", [KeyboardInterrupt, SystemExit, RuntimeError])
def test_exceptions_from_a_python_reconstructor_pass_through(exc):
    """Issue #27, item 7: KeyboardInterrupt or SystemExit raised inside a Python reconstructor
    became a ValueError; the callable's own exception now comes out of closed_loop unchanged."""
    cfg = nlwfs.Config.preset(
        "quick",
        pupil_pixels=32,
        output_pixels=8,
        actuators_across=4,
        filter_halfwidth_lod=8,
        iterations=5,
    )
    calls = []

    def rec(s):
        calls.append(1)
        if len(calls) == 3:
            raise exc("stop here")
        return np.zeros(16, np.float32)

    with pytest.raises(exc, match="stop here"):
        nlwfs.closed_loop(cfg, rec, runs=1, seed=0)
    assert len(calls) == 3


@pytest.mark.parametrize(("iterations", "runs"), [(400, 40), (3_000_000, 1)])
def test_ctrl_c_during_a_native_closed_loop_is_a_keyboard_interrupt(tmp_path, iterations, runs):
    """Issue #27, item 3: Ctrl-C during closed_loop (fresh process, Mvm.load then closed_loop)
    became a PanicException ("Failed to access NumPy array API capsule") and was ignored until
    the loop ended. Now a KeyboardInterrupt within one loop iteration: the native runs poll a
    cancel flag that the calling thread sets when Python's signal handler raises. The second
    case is one run of 3,000,000 iterations (minutes), so only a prompt stop passes."""
    import signal
    import subprocess
    import sys
    import time

    cfg = nlwfs.Config.preset("quick", iterations=400)
    nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=0, n_val=50).save(tmp_path / "m.safetensors")
    # The child gets Python's own SIGINT handler even where this test runs with SIGINT ignored
    # (a background job of a non-interactive shell: Python then installs none).
    script = f"""
import signal, sys, nlwfs
signal.signal(signal.SIGINT, signal.default_int_handler)
cfg = nlwfs.Config.preset("quick", iterations={iterations})
mvm = nlwfs.Mvm.load({str(tmp_path / "m.safetensors")!r})
print("started", flush=True)
try:
    nlwfs.closed_loop(cfg, mvm, runs={runs}, seed=0, progress=False)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(7)
print("finished", flush=True)
"""
    p = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert p.stdout.readline().strip() == "started"
    time.sleep(0.5)
    t0 = time.perf_counter()
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    waited = time.perf_counter() - t0
    assert "PanicException" not in err, err[-2000:]
    assert p.returncode == 7 and "interrupted" in out, (p.returncode, out, err[-2000:])
    assert waited < 10.0, waited  # the runs asked for take minutes


@pytest.fixture(scope="module")
def recorded():
    cfg = nlwfs.Config.preset("quick", r0_m=0.3, wind_ms=5.0, iterations=120)
    mvm = nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=0, n_val=50)
    rec = nlwfs.record_closed_loop(
        cfg, mvm, runs=3, seed=4, every=20, skip=30, photons=None, progress=False
    )
    return cfg, mvm, rec


def test_recording_does_not_perturb_the_loop_and_is_reproducible(recorded):
    """Issue #21 (data recorded in the closed loop): the runs are closed_loop's, bit for bit;
    the records are the asked steps of each run; the same call gives the same bytes; a run
    recorded alone (first_run) equals its part of a larger recording."""
    cfg, mvm, rec = recorded
    res = nlwfs.closed_loop(cfg, mvm, runs=3, seed=4, photons=None, progress=False)
    assert np.array_equal(res.strehl, rec.strehl)
    m, na = cfg.output_pixels, nlwfs.Simulator(cfg).num_actuators
    assert len(rec) == 3 * 5 and rec.measurements.shape == (15, 2, m, m)
    assert rec.coefficients.shape == (15, na) and rec.coefficients.dtype == np.float32
    assert rec.step.tolist() == [30, 50, 70, 90, 110] * 3
    assert rec.run.tolist() == [0] * 5 + [1] * 5 + [2] * 5
    np.testing.assert_allclose(
        rec.residual_rms, res.residual_rms[rec.run, rec.step], rtol=0, atol=0
    )
    again = nlwfs.record_closed_loop(
        cfg, mvm, runs=3, seed=4, every=20, skip=30, photons=None, progress=False
    )
    assert again.measurements.tobytes() == rec.measurements.tobytes()
    assert again.coefficients.tobytes() == rec.coefficients.tobytes()
    one = nlwfs.record_closed_loop(
        cfg, mvm, runs=1, first_run=2, seed=4, every=20, skip=30, photons=None, progress=False
    )
    assert one.measurements.tobytes() == rec.measurements[rec.run == 2].tobytes()
    assert one.run.tolist() == [2] * 5


def test_recorded_targets_are_what_the_sensor_sees(recorded):
    """The target of a frame is the DM fit of its residual: in this linear regime (0.46 rad
    RMS residual, noiseless) the MVM's estimate from the recorded frame follows it (correlation
    0.80 measured), and not the targets of other frames. (The frame of the target's DM shape
    alone is a different frame: correlation 0.14, since the residual is mostly fitting error,
    which the sensor sees and the DM cannot fit; that is why loop data matters.)"""
    cfg, mvm, rec = recorded
    est = mvm.reconstruct_batch(rec.measurements)
    assert np.corrcoef(est.ravel(), rec.coefficients.ravel())[0, 1] > 0.6
    other = np.roll(rec.coefficients, 5, axis=0)  # the same steps of the next run
    assert abs(np.corrcoef(est.ravel(), other.ravel())[0, 1]) < 0.3
    # The targets carry no piston-sized uniform command (the fit leaves piston out).
    assert abs(rec.coefficients.mean()) < 0.2 * rec.coefficients.std()


def test_recording_refuses_bad_arguments(recorded):
    cfg, mvm, _ = recorded
    for kw, msg in (
        (dict(every=0), "every"),
        (dict(skip=-1), "skip"),
        (dict(runs=0), "runs"),
        (dict(regularisation=0.0), "regularisation"),
        (dict(regularisation=float("nan")), "regularisation"),
        (dict(photons=-1.0), "photons"),
    ):
        with pytest.raises(ValueError, match=msg):
            nlwfs.record_closed_loop(cfg, mvm, progress=False, **kw)
    with pytest.raises(ValueError, match="native reconstructor"):
        nlwfs.record_closed_loop(cfg, lambda s: np.zeros(216, np.float32), progress=False)
    # Past the run's end: nothing recorded, the traces are still there.
    rec = nlwfs.record_closed_loop(cfg, mvm, runs=1, skip=10**6, progress=False)
    assert len(rec) == 0 and rec.strehl.shape == (1, cfg.iterations)
