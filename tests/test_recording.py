"""Closed-loop recordings as datasets (issue #21: train on data that contains what the loop
shows): nlwfs.record_closed_loop -> nlwfs.dataset.write_recording -> a store nlwfs train reads."""

from __future__ import annotations

import nlwfs
import numpy as np
import pytest
from nlwfs import cli
from nlwfs import dataset as D

TINY = dict(pupil_pixels=32, output_pixels=8, actuators_across=4, filter_halfwidth_lod=8)


@pytest.fixture(scope="module")
def rec():
    cfg = nlwfs.Config.preset("quick", **TINY, r0_m=0.15, wind_ms=10.0, iterations=60)
    mvm = nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=0, n_val=50)
    return nlwfs.record_closed_loop(cfg, mvm, runs=5, seed=1, every=3, skip=6, progress=False)


def test_store_holds_the_recording_bit_for_bit_split_by_run(rec, tmp_path, capsys):
    ds = D.write_recording(rec, tmp_path / "r.zarr", chunk_size=16, progress=False)
    assert len(ds) == len(rec) == 5 * 18 and ds.metadata["num_chunks"] == 6
    assert ds.measurements[:].tobytes() == rec.measurements.tobytes()
    assert ds.coefficients[:].tobytes() == rec.coefficients.tobytes()
    np.testing.assert_allclose(ds.sigma[:], np.sqrt((rec.coefficients.astype(float) ** 2).mean(1)))
    # The last of 5 runs (20 %) is the validation set: no frame of a validation run trains.
    assert set(rec.run[ds.val_indices]) == {4} and 4 not in set(rec.run[ds.train_indices])
    assert np.array_equal(np.sort(np.r_[ds.train_indices, ds.val_indices]), np.arange(len(rec)))
    src = ds.metadata["source"]
    assert src["kind"] == "closed_loop" and src["every"] == 3 and src["skip"] == 6
    assert src["runs"] == [0, 4, 5] and src["regularisation"] == rec.regularisation
    assert cli.main(["dataset", "info", str(tmp_path / "r.zarr")]) == 0
    out = capsys.readouterr().out
    assert "closed loop (MVM)" in out and "split by run" in out and "6 of 6 complete" in out


def test_recorded_store_cannot_be_regenerated_and_overwrite_is_explicit(rec, tmp_path):
    path = tmp_path / "r.zarr"
    D.write_recording(rec, path, chunk_size=16, progress=False)
    with pytest.raises(ValueError, match="recorded samples"):
        D.generate_chunk(path, 0, force=True)
    with pytest.raises(FileExistsError, match="overwrite=True"):
        D.write_recording(rec, path, progress=False)
    ds = D.write_recording(rec, path, chunk_size=32, overwrite=True, progress=False)
    assert ds.metadata["chunk_size"] == 32
    # An interrupted write (a chunk marker missing) is refused on open, like a generated one.
    (path / "chunks_done" / "c" / "1").unlink()
    with pytest.raises(ValueError, match="incomplete"):
        D.open(path)
    # A folder that is not a dataset is never deleted.
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="not an nlwfs dataset"):
        D.write_recording(rec, tmp_path / "mine", overwrite=True, progress=False)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_bad_recordings_are_refused(rec, tmp_path):
    import dataclasses

    with pytest.raises(ValueError, match="LoopRecording"):
        D.write_recording({"measurements": 1}, tmp_path / "a.zarr", progress=False)
    bad = dataclasses.replace(rec, coefficients=rec.coefficients[:, :5])
    with pytest.raises(ValueError, match="do not match its config"):
        D.write_recording(bad, tmp_path / "b.zarr", progress=False)
    nan = rec.measurements.copy()
    nan[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        D.write_recording(dataclasses.replace(rec, measurements=nan), tmp_path / "c.zarr")
    for v in (0.0, 1.0, 2):
        with pytest.raises(ValueError, match="val_fraction"):
            D.write_recording(rec, tmp_path / "d.zarr", val_fraction=v, progress=False)
    assert not any((tmp_path / n).exists() for n in ("a.zarr", "b.zarr", "c.zarr", "d.zarr"))
    # One run: split per sample, seeded.
    one = nlwfs.record_closed_loop(rec.config, "oracle", runs=1, every=2, progress=False)
    ds = D.write_recording(one, tmp_path / "one.zarr", progress=False)
    assert ds.metadata["n_val"] == round(0.2 * len(one))
    assert "by sample" in ds.metadata["source"]["split"]


def test_cli_record(tmp_path, capsys):
    cfg = nlwfs.Config.preset("quick", **TINY)
    nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=0, n_val=50).save(tmp_path / "m.safetensors")
    sets = [a for k, v in {**TINY, "iterations": 40}.items() for a in ("--set", f"{k}={v}")]
    base = ["dataset", "record", "--preset", "quick", *sets, "--runs", "3", "--every", "4"]
    out = str(tmp_path / "loop.zarr")
    argv = [*base, "--mvm", str(tmp_path / "m.safetensors"), "--out", out, "--no-progress"]
    assert cli.main(argv) == 0
    assert "30 frames (20 train / 10 val) from 3 runs of MVM" in capsys.readouterr().out
    assert D.open(out).metadata["source"]["every"] == 4
    assert cli.main(argv) == 2  # exists
    assert "overwrite" in capsys.readouterr().err
    assert cli.main([*base, "--out", str(tmp_path / "x.zarr")]) == 2  # no reconstructor
    assert "--mvm, --model" in capsys.readouterr().err
    assert cli.main([*base, "--oracle", "--out", out, "--overwrite", "--no-progress"]) == 0
    assert D.open(out).metadata["source"]["reconstructor"] == "oracle"


def test_store_labelled_with_the_mvms_config(tmp_path):
    """A recording at r0 = 15 cm labelled with the config its MVM was calibrated on: the store's
    config hash is the MVM's (nlwfs train accepts the pair), the loop's conditions stay in
    `source`; a label with another sensor is refused."""
    cfg = nlwfs.Config.preset("quick", **TINY)
    mvm = nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=0, n_val=50)
    loop = cfg.replace(r0_m=0.15, wind_ms=10.0, iterations=30)
    rec = nlwfs.record_closed_loop(loop, mvm, runs=2, every=5, progress=False)
    ds = D.write_recording(rec, tmp_path / "r.zarr", config=mvm.config, progress=False)
    assert ds.metadata["config_hash"] == mvm.config_hash == cfg.hash() != loop.hash()
    src = ds.metadata["source"]
    assert src["r0_m"] == 0.15 and src["wind_ms"] == 10.0 and src["loop_config_hash"] == loop.hash()
    with pytest.raises(ValueError, match="another sensor"):
        D.write_recording(rec, tmp_path / "s.zarr", config=cfg.replace(photons=1e3))
    assert not (tmp_path / "s.zarr").exists()


def test_several_conditions_in_one_store(tmp_path, capsys):
    """Recordings at several (r0, wind) conditions go into one store: runs numbered apart, every
    condition validated (its last runs), the conditions listed in source['parts']; different
    conditions need a label, different sensors are refused."""
    cfg = nlwfs.Config.preset("quick", **TINY, iterations=40)
    mvm = nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=0, n_val=50)
    recs = [
        nlwfs.record_closed_loop(cfg.replace(r0_m=r0, wind_ms=v), mvm, runs=5, every=8)
        for r0, v in ((0.2, 5.0), (0.1, 10.0))
    ]
    with pytest.raises(ValueError, match="pass config="):
        D.write_recording(recs, tmp_path / "x.zarr", progress=False)
    ds = D.write_recording(recs, tmp_path / "r.zarr", config=mvm.config, progress=False)
    assert len(ds) == 2 * 5 * 5
    assert ds.measurements[:].tobytes() == np.concatenate([r.measurements for r in recs]).tobytes()
    parts = ds.metadata["source"]["parts"]
    assert [(p["r0_m"], p["wind_ms"], p["runs"]) for p in parts] == [(0.2, 5.0, 5), (0.1, 10.0, 5)]
    # Runs 0-4 (first condition) and 5-9 (second): runs 4 and 9 validate.
    run_of = np.concatenate([recs[0].run, recs[1].run + 5])
    assert sorted(set(run_of[ds.val_indices])) == [4, 9]
    other = nlwfs.record_closed_loop(cfg.replace(photons=1e3), "oracle", runs=2, every=8)
    with pytest.raises(ValueError, match="different sensors"):
        D.write_recording([recs[0], other], tmp_path / "y.zarr", config=mvm.config)
    # The command line: --condition, repeated.
    mvm.save(tmp_path / "m.safetensors")
    sets = [a for k, v in {**TINY, "iterations": 40}.items() for a in ("--set", f"{k}={v}")]
    argv = [
        "dataset",
        "record",
        "--preset",
        "quick",
        *sets,
        "--mvm",
        str(tmp_path / "m.safetensors"),
    ]
    argv += ["--condition", "20:5", "--condition", "10:10", "--runs", "5", "--every", "8"]
    assert cli.main([*argv, "--out", str(tmp_path / "c.zarr"), "--no-progress"]) == 0
    assert "50 frames (40 train / 10 val) from 10 runs" in capsys.readouterr().out
    c = D.open(tmp_path / "c.zarr")
    assert c.measurements[:].tobytes() == ds.measurements[:].tobytes()
    assert c.metadata["config_hash"] == mvm.config_hash
    assert cli.main([*argv, "--condition", "abc", "--out", str(tmp_path / "d.zarr")]) == 2
    assert "R0_CM:WIND_MS" in capsys.readouterr().err
