"""Dataset generation: determinism, kill and resume, refusals, statistics, split, lazy reading."""

import errno
import math
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import nlwfs
import numpy as np
import pytest
from nlwfs import cli
from nlwfs import dataset as D

TINY = dict(pupil_pixels=32, output_pixels=8, actuators_across=4, filter_halfwidth_lod=8)
# Slow enough per chunk (~40 ms) that a poll can catch a run halfway through.
SMALL = dict(pupil_pixels=64, output_pixels=16, actuators_across=8, filter_halfwidth_lod=16)
N = 300


@pytest.fixture(scope="module")
def tiny():
    return nlwfs.Config.preset("quick", **TINY)


@pytest.fixture(scope="module")
def reference(tiny, tmp_path_factory):
    """A clean sequential run, and the same samples computed directly in one batch."""
    path = tmp_path_factory.mktemp("ref") / "ref.zarr"
    ds = D.generate(tiny, N, path, seed=7, workers=1, chunk_size=64, progress=False)
    return ds, _arrays(ds)


def _arrays(ds):
    return {
        "measurements": ds.measurements[:],
        "coefficients": ds.coefficients[:],
        "sigma": ds.sigma[:],
        "train": ds.train_indices,
        "val": ds.val_indices,
    }


def _assert_identical(a, b):
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), f"{k} differs"


# -- per-sample draws -----------------------------------------------------------------------
def test_random_coefficients_depend_only_on_seed_and_index():
    s_all, c_all = D.random_coefficients(16, np.arange(50), seed=3)
    s_sub, c_sub = D.random_coefficients(16, np.array([41, 7, 7, 0]), seed=3)
    assert c_all.dtype == np.float32 and c_all.shape == (50, 16) and s_all.dtype == np.float64
    np.testing.assert_array_equal(c_sub, c_all[[41, 7, 7, 0]])
    np.testing.assert_array_equal(s_sub, s_all[[41, 7, 7, 0]])
    s_other, _ = D.random_coefficients(16, np.arange(50), seed=4)
    assert not np.any(s_other == s_all)
    e_s, e_c = D.random_coefficients(16, np.array([], dtype=int), seed=3)
    assert e_s.shape == (0,) and e_c.shape == (0, 16)


def test_sigma_is_log_uniform_and_coefficients_have_std_sigma():
    lo, hi = D.DEFAULT_RMS_RANGE
    sigma, _ = D.random_coefficients(1, np.arange(20_000), seed=0)
    assert sigma.min() >= lo and sigma.max() <= hi
    # Kolmogorov-Smirnov of log(sigma) against uniform on [log lo, log hi]; 1% critical value.
    u = np.sort((np.log(sigma) - math.log(lo)) / (math.log(hi) - math.log(lo)))
    n = u.size
    ks = max(np.max(np.arange(1, n + 1) / n - u), np.max(u - np.arange(n) / n))
    assert ks < 1.63 / math.sqrt(n), ks
    # Binned counts in log space: chi-square with 19 degrees of freedom, 0.1% critical value.
    counts, _ = np.histogram(u, bins=20, range=(0, 1))
    chi2 = np.sum((counts - n / 20) ** 2 / (n / 20))
    assert chi2 < 43.8, chi2
    # A plain uniform in sigma would put ~half the samples above 2.5 rad; log-uniform 9.3%.
    assert 0.085 < np.mean(sigma > 2.5) < 0.102  # ln 2 / ln(5 / 0.003) = 0.0934

    sigma, c = D.random_coefficients(848, np.arange(300), seed=1)
    ratio = c.astype(np.float64).std(axis=1) / sigma
    assert np.all(np.abs(ratio - 1) < 0.12), (ratio.min(), ratio.max())  # ~2.4% per sample
    assert abs(ratio.mean() - 1) < 0.01
    assert abs(np.mean(c / sigma[:, None])) < 0.01

    sigma, _ = D.random_coefficients(4, np.arange(100), seed=1, rms_range=(0.5, 0.5))
    np.testing.assert_allclose(sigma, 0.5)


def test_stored_statistics(reference, tiny):
    ds, ref = reference
    sigma, c = ref["sigma"], ref["coefficients"]
    assert ds.metadata["rms_range"] == [0.003, 5.0]
    assert sigma.min() >= 0.003 and sigma.max() <= 5.0
    # Pooled over samples: c / sigma is standard normal.
    z = c / sigma[:, None]
    assert abs(z.std() - 1) < 0.03 and abs(z.mean()) < 0.03
    # Noise is on: the measurement of a sample is not the noiseless one.
    sim = nlwfs.Simulator(tiny)
    clean = sim.measure_batch(c[:4])
    assert not np.array_equal(clean, ref["measurements"][:4])


# -- determinism ----------------------------------------------------------------------------
def test_identical_across_workers_chunk_sizes_and_executors(reference, tiny, tmp_path):
    _, ref = reference
    runs = [
        dict(workers=2, chunk_size=64),
        dict(workers=3, chunk_size=50),
        dict(workers=2, chunk_size=N),
        dict(workers=1, chunk_size=7),
        dict(workers=2, chunk_size=128, executor="process"),
    ]
    for k, kw in enumerate(runs):
        ds = D.generate(tiny, N, tmp_path / f"r{k}.zarr", seed=7, progress=False, **kw)
        assert ds.complete and len(ds) == N
        _assert_identical(ref, _arrays(ds))
    # And equal to drawing and simulating all samples in one batch.
    sigma, c = D.random_coefficients(16, np.arange(N), seed=7)
    meas = nlwfs.Simulator(tiny).measure_batch(c, photons=tiny.photons, seed=7, first_index=0)
    assert meas.tobytes() == ref["measurements"].tobytes()
    assert c.tobytes() == ref["coefficients"].tobytes()
    assert sigma.tobytes() == ref["sigma"].tobytes()


def test_generate_chunk_is_idempotent(reference, tiny, tmp_path):
    _, ref = reference
    path = tmp_path / "c.zarr"
    meta = D.create(tiny, N, path, seed=7, chunk_size=64)
    assert meta["num_chunks"] == 5 and D.missing_chunks(path) == [0, 1, 2, 3, 4]
    for k in (4, 1, 0, 3, 2):  # any order
        assert D.generate_chunk(str(path), k) == (N - 256 if k == 4 else 64)
    assert D.generate_chunk(path, 2) == 0  # already complete
    assert D.generate_chunk(path, 2, force=True) == 64
    assert D.missing_chunks(path) == []
    _assert_identical(ref, _arrays(D.open(path)))
    with pytest.raises(ValueError, match="out of range"):
        D.generate_chunk(path, 5)


# -- interruption ---------------------------------------------------------------------------
def _done_count(path: Path) -> int:
    d = path / "chunks_done" / "c"
    try:
        return sum(1 for f in d.iterdir() if not f.name.startswith("."))
    except FileNotFoundError:
        return 0


def test_sigkill_then_resume_equals_uninterrupted_run(tmp_path):
    cfg = nlwfs.Config.preset("quick", **SMALL)
    n, cs = 2000, 50
    total = n // cs
    killed = tmp_path / "killed.zarr"
    sets = [a for k, v in SMALL.items() for a in ("--set", f"{k}={v}")]
    base = [sys.executable, "-m", "nlwfs", "dataset", "generate", "--preset", "quick", *sets]
    base += ["--samples", str(n), "--chunk-size", str(cs), "--seed", "5", "--out", str(killed)]
    proc = subprocess.Popen(
        [*base, "--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.monotonic() + 60
        while _done_count(killed) < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        assert proc.poll() is None, "the run finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    missing = D.missing_chunks(killed)
    assert 0 < len(missing) < total - 2, missing
    with pytest.raises(ValueError, match="incomplete"):
        D.open(killed)

    clean = D.generate(cfg, n, tmp_path / "clean.zarr", seed=5, chunk_size=cs, progress=False)
    ref = _arrays(clean)
    # Every chunk marked complete really is complete.
    part = D.open(killed, allow_incomplete=True)
    for k in sorted(set(range(total)) - set(missing)):
        sl = slice(k * cs, (k + 1) * cs)
        assert part.measurements[sl].tobytes() == ref["measurements"][sl].tobytes(), k
        assert part.coefficients[sl].tobytes() == ref["coefficients"][sl].tobytes(), k

    # Without --resume the CLI refuses; with it, only the missing chunks are redone.
    r = subprocess.run(base, capture_output=True, text=True)
    assert r.returncode == 2 and "--resume" in r.stderr
    mtimes = {
        k: os.stat(killed / "chunks_done" / "c" / str(k)).st_mtime_ns
        for k in range(total)
        if k not in missing
    }
    r = subprocess.run([*base, "--resume", "--no-progress"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"{sum(min(n, (k + 1) * cs) - k * cs for k in missing)} generated" in r.stdout
    for k, t in mtimes.items():
        assert os.stat(killed / "chunks_done" / "c" / str(k)).st_mtime_ns == t
    assert not list(killed.rglob("*.partial"))
    _assert_identical(ref, _arrays(D.open(killed)))


def test_failed_write_marks_nothing(reference, tiny, tmp_path, monkeypatch):
    _, ref = reference
    path = tmp_path / "full.zarr"
    real = D._write_chunk_data

    def disk_full(p, start, sigma, coeffs, meas):
        if start == 128:
            real(p, start, sigma[:10], coeffs[:10], meas[:10])  # part of the chunk lands
            raise OSError(errno.ENOSPC, "No space left on device")
        real(p, start, sigma, coeffs, meas)

    monkeypatch.setattr(D, "_write_chunk_data", disk_full)
    with pytest.raises(OSError, match="No space"):
        D.generate(tiny, N, path, seed=7, workers=1, chunk_size=64, progress=False)
    assert D.missing_chunks(path) == [2, 3, 4]
    monkeypatch.setattr(D, "_write_chunk_data", real)
    ds = D.generate(tiny, N, path, seed=7, chunk_size=64, resume=True, progress=False)
    _assert_identical(ref, _arrays(ds))


# -- refusals and errors --------------------------------------------------------------------
def test_mismatch_refused_and_overwrite(reference, tiny, tmp_path):
    path = tmp_path / "d.zarr"
    D.generate(tiny, 40, path, seed=1, chunk_size=16, progress=False)
    token = D.open(path).metadata["store_token"]
    with pytest.raises(FileExistsError, match="resume"):
        D.generate(tiny, 40, path, seed=1, chunk_size=16, progress=False)
    for kw, what in (
        (dict(config=tiny.replace(photons=1e4)), "config_hash"),
        (dict(config=tiny.replace(beta=1.0)), "config_hash"),
        (dict(seed=2), "seed"),
        (dict(n_samples=41), "n_samples"),
        (dict(rms_range=(0.01, 5.0)), "rms_range"),
        (dict(chunk_size=8), "chunk_size"),
    ):
        args = dict(config=tiny, n_samples=40, path=path, seed=1, chunk_size=16) | kw
        with pytest.raises(ValueError, match=what):
            D.generate(**args, resume=True, progress=False)
    # Same settings (the preset name does not count): resuming a complete store does nothing.
    ds = D.generate(tiny.replace(name="renamed"), 40, path, seed=1, resume=True, progress=False)
    assert ds.metadata["store_token"] == token
    # Overwrite replaces it.
    other = tiny.replace(photons=1e4)
    ds = D.generate(other, 30, path, seed=2, chunk_size=16, overwrite=True, progress=False)
    assert ds.config == other and ds.metadata["seed"] == 2 and len(ds) == 30
    assert ds.metadata["config_hash"] == other.hash() != tiny.hash()
    assert ds.metadata["store_token"] != token
    # A directory that is not a dataset is neither written into nor deleted.
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    for kw in (dict(), dict(overwrite=True), dict(resume=True)):
        with pytest.raises(FileExistsError, match="not an nlwfs dataset"):
            D.generate(tiny, 10, tmp_path / "mine", progress=False, **kw)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
    # An empty directory is fine; resume of a store that does not exist creates it.
    (tmp_path / "empty").mkdir()
    assert len(D.generate(tiny, 10, tmp_path / "empty", progress=False)) == 10
    assert len(D.generate(tiny, 10, tmp_path / "new", resume=True, progress=False)) == 10


def test_bad_arguments(tiny, tmp_path):
    p = tmp_path / "x.zarr"
    for kw in (
        dict(n_samples=0),
        dict(n_samples=2.5),
        dict(chunk_size=0),
        dict(chunk_size=10**7),
        dict(seed=-1),
        dict(seed=2**40),
        dict(rms_range=(5.0, 0.003)),
        dict(rms_range=(0.0, 1.0)),
        dict(rms_range=(1.0,)),
        dict(workers=0),
        dict(executor="gpu"),
    ):
        with pytest.raises(ValueError):
            D.generate(**(dict(config=tiny, n_samples=10, path=p, progress=False) | kw))
        assert not p.exists()
    with pytest.raises(ValueError, match="in flight"):
        D.generate(tiny, 10**6, p, workers=64, chunk_size=10**5, progress=False)
    assert not p.exists()
    with pytest.raises(ValueError, match="Config"):
        D.generate("paper", 10, p)
    with pytest.raises(FileNotFoundError):
        D.open(tmp_path / "nothing.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match="not an nlwfs dataset"):
        D.open(tmp_path / "plain")


def test_cli(reference, tmp_path, capsys):
    out = tmp_path / "cli.zarr"
    sets = [a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]
    argv = ["dataset", "generate", "--preset", "quick", *sets, "--samples", "50", "--out", str(out)]
    assert cli.main([*argv, "--seed", "3", "--chunk-size", "20", "--no-progress"]) == 0
    assert "50 samples (40 train / 10 val)" in capsys.readouterr().out
    assert cli.main([*argv, "--seed", "4", "--resume"]) == 2
    assert "different settings" in capsys.readouterr().err
    assert cli.main([*argv, "--samples", "0"]) == 2
    assert "n_samples" in capsys.readouterr().err
    assert cli.main(["dataset", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "3 of 3 complete" in text and nlwfs.Config.preset("quick", **TINY).hash() in text
    assert cli.main(["dataset", "info", str(tmp_path / "none")]) == 2


# -- split and reading ----------------------------------------------------------------------
def test_split_is_80_20_disjoint_complete_deterministic(reference):
    ds, ref = reference
    train, val = ds.train_indices, ds.val_indices
    assert train.dtype == np.int64 and val.dtype == np.int64
    assert len(train) == 240 and len(val) == 60
    assert np.intersect1d(train, val).size == 0
    np.testing.assert_array_equal(np.union1d(train, val), np.arange(N))
    t2, v2 = D.split_indices(N, 7)
    np.testing.assert_array_equal(t2, train)
    np.testing.assert_array_equal(v2, val)
    t3, _ = D.split_indices(N, 8)
    assert not np.array_equal(t3, train)
    assert v2.min() < 30 and v2.max() > N - 30  # spread over the set, not a block
    for n in (1, 4, 5, 80_000):
        t, v = D.split_indices(n, 0)
        assert len(v) == round(0.2 * n) and len(t) + len(v) == n


def test_lazy_reading_matches_full_reading(reference, tiny):
    ds, ref = reference
    md = ds.metadata
    assert len(ds) == N
    assert ds.config == tiny and md["config_hash"] == tiny.hash() == ds.config_hash
    assert nlwfs.Config.from_json(md["config"]) == tiny
    assert md["seed"] == 7 and md["nlwfs_version"] == nlwfs.__version__
    assert md["rms_range"] == [0.003, 5.0] and md["num_actuators"] == 16
    m, c, s = ds.measurements, ds.coefficients, ds.sigma
    assert m.shape == (N, 2, 8, 8) and m.dtype == np.float32 and len(m) == N
    assert c.shape == (N, 16) and c.dtype == np.float32 and s.dtype == np.float64
    full = ref["measurements"]
    rng = np.random.default_rng(0)
    idx = rng.integers(0, N, 37)
    for key in (5, -1, slice(10, 20), slice(250, None, 7), idx, [3, 3, 0], np.array([], int)):
        np.testing.assert_array_equal(m[key], full[key])
        np.testing.assert_array_equal(c[key], ref["coefficients"][key])
        np.testing.assert_array_equal(s[key], ref["sigma"][key])
    mask = rng.random(N) < 0.1
    np.testing.assert_array_equal(m[mask], full[mask])
    np.testing.assert_array_equal(m[idx, 1], full[idx, 1])
    np.testing.assert_array_equal(m[(slice(0, 9), 0, 3)], full[:9, 0, 3])
    np.testing.assert_array_equal(np.asarray(c), ref["coefficients"])
    x, y = ds[ds.val_indices[:5]]
    np.testing.assert_array_equal(x, full[ds.val_indices[:5]])
    np.testing.assert_array_equal(y, ref["coefficients"][ds.val_indices[:5]])
    with pytest.raises(IndexError):
        m[N]
    with pytest.raises(IndexError):
        m[np.array([0, N])]
    # Picklable for DataLoader workers, and still lazy after unpickling.
    m2 = pickle.loads(pickle.dumps(m))
    assert m2._arr is None
    np.testing.assert_array_equal(m2[idx], full[idx])
    assert "300 samples" in repr(ds)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda m: m.pop("store_token"), "'store_token' is missing"),
        (lambda m: m.update(num_chunks=10**9), "'num_chunks' is 1000000000"),
        (lambda m: m.update(chunk_size="64"), "'chunk_size' must be an integer"),
        (lambda m: m.update(n_train=1), "'n_train'"),
        (lambda m: m.pop("config"), "'config' is missing"),
    ],
)
def test_damaged_metadata_is_refused_by_name(reference, tmp_path, capsys, damage, message):
    """Issue #27, items 11 and 21: a store missing `store_token` gave a KeyError traceback
    from `nlwfs dataset info`, a corrupted `num_chunks = 10**9` made `open` run for hours."""
    import json
    import shutil

    from nlwfs.cli import main

    src = Path(reference[0].path)
    dst = tmp_path / "d.zarr"
    shutil.copytree(src, dst)
    doc = json.loads((dst / "zarr.json").read_text())
    damage(doc["attributes"][D._ATTR])
    (dst / "zarr.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=message):
        D.open(dst)
    assert main(["dataset", "info", str(dst)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("nlwfs: error:") and "damaged" in err and "Traceback" not in err


# -- damage: lost files and flipped bits (issue #27, items 6 and 20) ------------------------
def _copy_store(ds, dst):
    import shutil

    shutil.copytree(Path(ds.path), dst)
    return dst


def _inner_codecs(path, name):
    """The codec names of an array's chunks (for a sharded array, of its inner chunks)."""
    import json

    codecs = json.loads((path / name / "zarr.json").read_text())["codecs"]
    if codecs[0]["name"] == "sharding_indexed":
        codecs = codecs[0]["configuration"]["codecs"]
    return [c["name"] for c in codecs]


def test_deleted_shard_is_refused_by_name_and_resume_rebuilds_it(reference, tiny, tmp_path, capsys):
    """Item 6: `rm ds.zarr/measurements/c/9/0/0/0` left a store that said complete, read the
    chunk as zeros and was not repaired by --resume."""
    ds, ref = reference
    dst = _copy_store(ds, tmp_path / "d.zarr")
    shard = dst / "measurements" / "c" / "2" / "0" / "0" / "0"
    assert shard.is_file() and (dst / "chunks_done" / "c" / "2").is_file()
    shard.unlink()
    (dst / "sigma" / "c" / "4").write_bytes(b"")  # an emptied file is lost too
    with pytest.raises(ValueError, match=r"measurements/c/2/0/0/0.*sigma/c/4.*--resume"):
        D.open(dst)
    assert D.missing_chunks(dst) == [2, 4]
    part = D.open(dst, allow_incomplete=True)
    assert part.missing_chunks == [2, 4] and not part.complete
    assert cli.main(["dataset", "info", str(dst)]) == 1
    out = capsys.readouterr().out
    assert "DAMAGED" in out and "measurements/c/2/0/0/0" in out
    markers = dst / "chunks_done" / "c"
    kept = {k: os.stat(markers / str(k)).st_mtime_ns for k in (0, 1, 3)}
    fixed = D.generate(tiny, N, dst, seed=7, chunk_size=64, resume=True, progress=False)
    assert fixed.complete and shard.is_file()
    assert {k: os.stat(markers / str(k)).st_mtime_ns for k in kept} == kept  # only 2, 4 redone
    _assert_identical(ref, _arrays(D.open(dst)))
    # generate_chunk, the distributed task, repairs such a chunk too instead of skipping it.
    (dst / "coefficients" / "c" / "1" / "0").unlink()
    assert D.generate_chunk(dst, 1) == 64
    _assert_identical(ref, _arrays(D.open(dst)))


def test_flipped_bits_in_a_shard_are_refused_by_name(reference, tiny, tmp_path):
    """Item 20: 8 flipped bits in a coefficients shard read back wrong silently."""
    ds, ref = reference
    dst = _copy_store(ds, tmp_path / "d.zarr")
    shard = dst / "coefficients" / "c" / "1" / "0"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    damaged = D.open(dst)  # every file is there: only reading finds the damage
    c = damaged.coefficients
    where = r"'coefficients', chunk 1 \(samples 64 to 127, file coefficients/c/1/0\)"
    for key in (slice(None), 100, -200, np.array([3, 70]), slice(60, 70)):
        with pytest.raises(ValueError, match=where + r".*damaged.*chunks_done/c/1.*--resume"):
            c[key]
    with pytest.raises(ValueError, match="'coefficients'"):
        damaged[70]
    # The other chunks and arrays still read, and right.
    np.testing.assert_array_equal(c[:64], ref["coefficients"][:64])
    np.testing.assert_array_equal(c[np.array([0, 299])], ref["coefficients"][[0, 299]])
    np.testing.assert_array_equal(damaged.measurements[:], ref["measurements"])
    # The repair the message suggests works: delete the file, resume.
    shard.unlink()
    fixed = D.generate(tiny, N, dst, seed=7, chunk_size=64, resume=True, progress=False)
    _assert_identical(ref, _arrays(fixed))


def test_new_stores_carry_crc32c_checksums(reference, capsys):
    ds, _ = reference
    path = Path(ds.path)
    assert _inner_codecs(path, "measurements") == ["bytes", "blosc", "crc32c"]
    assert _inner_codecs(path, "coefficients") == ["bytes", "blosc", "crc32c"]
    assert _inner_codecs(path, "sigma") == ["bytes", "crc32c"]
    for name in ("train_indices", "val_indices"):
        assert _inner_codecs(path, name)[-1] == "crc32c", name
    assert ds.metadata["format_version"] == 1  # the arrays describe their codecs themselves
    assert cli.main(["dataset", "info", str(path)]) == 0
    assert "crc32c on every chunk" in capsys.readouterr().out


def test_store_without_checksums_still_opens_and_reads(
    reference, tiny, tmp_path, monkeypatch, capsys
):
    """Stores made before item 20 (no crc32c) open, read the same values, and are repaired."""
    _, ref = reference
    path = tmp_path / "old.zarr"
    monkeypatch.setattr(D, "_CHECKSUM", False)
    D.generate(tiny, N, path, seed=7, workers=1, chunk_size=64, progress=False)
    monkeypatch.undo()
    assert _inner_codecs(path, "measurements") == ["bytes", "blosc"]
    assert _inner_codecs(path, "sigma") == ["bytes"]
    ds = D.open(path)
    assert ds.complete
    _assert_identical(ref, _arrays(ds))  # the checksum changes the bytes, not the values
    assert cli.main(["dataset", "info", str(path)]) == 0
    assert "checksums    none" in capsys.readouterr().out
    new = Path(reference[0].path) / "coefficients" / "c" / "0" / "0"
    assert new.stat().st_size == (path / "coefficients" / "c" / "0" / "0").stat().st_size + 4
    (path / "measurements" / "c" / "3" / "0" / "0" / "0").unlink()
    with pytest.raises(ValueError, match="measurements/c/3/0/0/0"):
        D.open(path)
    ds = D.generate(tiny, N, path, seed=7, chunk_size=64, resume=True, progress=False)
    assert _inner_codecs(path, "measurements") == ["bytes", "blosc"]  # still its own codecs
    _assert_identical(ref, _arrays(ds))


def test_resume_with_overwrite_is_refused(tiny, tmp_path, capsys):
    """Issue #27 (messages): --resume with --overwrite silently replaced a store made with other
    settings; the pair is now refused, in the API and on the command line."""
    path = tmp_path / "d.zarr"
    D.generate(tiny, 20, path, seed=1, chunk_size=16, progress=False)
    token = D.open(path).metadata["store_token"]
    with pytest.raises(ValueError, match="resume and overwrite exclude each other"):
        D.generate(tiny, 30, path, seed=2, resume=True, overwrite=True, progress=False)
    assert D.open(path).metadata["store_token"] == token
    sets = [a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]
    argv = ["dataset", "generate", "--preset", "quick", *sets, "--samples", "30", "--out"]
    with pytest.raises(SystemExit) as e:
        cli.main([*argv, str(path), "--resume", "--overwrite", "--no-progress"])
    assert e.value.code == 2 and "not allowed with" in capsys.readouterr().err
    assert D.open(path).metadata["store_token"] == token


def test_truncated_root_is_named_and_overwrite_replaces_it(tiny, tmp_path):
    """Issue #27 (messages): a truncated root zarr.json was 'not an nlwfs dataset' and
    --overwrite refused it too. Now it is named as damaged, resume refuses it, overwrite
    replaces it; a folder without the dataset's own folders is still never deleted."""
    path = tmp_path / "d.zarr"
    D.generate(tiny, 20, path, seed=1, chunk_size=16, progress=False)
    root = path / "zarr.json"
    root.write_bytes(root.read_bytes()[:30])
    with pytest.raises(ValueError, match="is damaged: its zarr.json cannot be parsed"):
        D.open(path)
    with pytest.raises(ValueError, match="damaged.*overwrite"):
        D.generate(tiny, 20, path, seed=1, chunk_size=16, resume=True, progress=False)
    ds = D.generate(tiny, 20, path, seed=1, chunk_size=16, overwrite=True, progress=False)
    assert len(ds) == 20 and D.open(path).metadata["seed"] == 1
    # The same truncated file in a folder that is not a store: refused, nothing deleted.
    mine = tmp_path / "mine"
    (mine / "measurements").mkdir(parents=True)
    (mine / "zarr.json").write_bytes(b'{"zarr_format": 3, "no')
    with pytest.raises(FileExistsError, match="not an nlwfs dataset"):
        D.generate(tiny, 10, mine, overwrite=True, progress=False)
    assert (mine / "zarr.json").exists()
