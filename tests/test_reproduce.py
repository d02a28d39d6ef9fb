"""``nlwfs reproduce``: the whole chain on a tiny plan, caching, --force, invalidation, report."""

from __future__ import annotations

import importlib.util
import json
import os
import time
from pathlib import Path

import nlwfs
import numpy as np
import pytest
from nlwfs import reproduce as R
from nlwfs.report import check_findings

HAS_TRAINING = all(importlib.util.find_spec(m) is not None for m in ("nlwfs_train", "torch"))
needs_training = pytest.mark.skipif(not HAS_TRAINING, reason="needs nlwfs_train and torch")

TINY_CONFIG = dict(pupil_pixels=64, output_pixels=16, actuators_across=8, filter_halfwidth_lod=20.0)


def tiny_plan(**changes: object) -> R.Plan:
    """One beta, two seeing conditions, a handful of samples, epochs and iterations."""
    p = R.plan_for("quick").replace(
        config_overrides=dict(TINY_CONFIG),
        samples=192,
        epochs=2,
        lr_step=1,
        mvm_n_val=64,
        fig5_betas=(1 / 3,),
        fig5_rms=(0.05, 0.5),
        fig5_wavefronts=4,
        table2_betas=(1 / 3,),
        r0_cm=(20.0, 10.0),
        wind_ms=(5.0,),
        runs=2,
        iterations=24,
        last=8,
        alpha_factors=(0.1, 1.0),
        scan_runs=2,
        fig7_conditions=((20.0, 5.0),),
        fig7_photons=(1e4, 1e6),
        fitting_screens=4,
    )
    return p.replace(**changes) if changes else p


def stamps(out: Path) -> dict[str, dict]:
    return {
        p.name.split(".")[0]: json.loads(p.read_text())
        for p in sorted((out / "stages").glob("*.stamp.json"))
    }


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, R.RunResult, float]:
    if not HAS_TRAINING:
        pytest.skip("needs nlwfs_train and torch")
    out = tmp_path_factory.mktemp("repro") / "run"
    t0 = time.perf_counter()
    res = R.run(tiny_plan(), out, workers=2, progress=False, log=lambda s: None)
    return out, res, time.perf_counter() - t0


# -- the plan -----------------------------------------------------------------------------------
def test_plans_cover_the_presets_and_the_paper_grid() -> None:
    for name in ("quick", "paper"):
        p = R.plan_for(name)
        assert p.base_config().name == name
        assert p.betas == (0.0, 1 / 3, 1.0)
        assert len(p.conditions()) == 18  # 2 betas x 3 r0 x 3 v
        est = p.estimate_s(cores=2)
        assert set(est) == {s.name for s in R.STAGES}
        assert all(v >= 0 for v in est.values())
    q, paper = R.plan_for("quick"), R.plan_for("paper")
    assert paper.samples == 80_000 and paper.runs == 20 and paper.iterations == 1000
    assert paper.epochs == 100 and paper.lr_step == 20
    # bf16 autocast only where the hardware has bf16 units (emulated on a CPU it is 10-20x
    # slower than fp32): nlwfs_train's --precision auto decides on the machine that trains.
    assert q.precision == paper.precision == "auto" and q.device == paper.device == "auto"
    # The quick run must fit the budget (<= ~30 min of compute on 2 cores).
    assert sum(q.estimate_s(cores=2).values()) < 30 * 60
    assert sum(paper.estimate_s(cores=2).values()) > 10 * sum(q.estimate_s(cores=2).values())
    # The configured flux is taken from Table 2, not rerun.
    assert 1e6 not in q.fig7_fluxes() and 1e4 in q.fig7_fluxes()
    with pytest.raises(ValueError, match="no reproduce plan"):
        R.plan_for("nope")


def test_paper_table2_constant_matches_the_paper() -> None:
    t = R.PAPER_TABLE2
    assert set(t) == {"1/3", "1"}
    assert all(len(v) == 9 for v in t.values())
    assert t["1/3"][(10, 10)] == {"MVM": (35.0, 3.4), "CNN": (15.8, 4.6), "CNN+MVM": (47.6, 1.3)}
    assert t["1"][(6.7, 5)]["CNN+MVM"] == (11.7, 5.1)
    assert t["1"][(20, 0)]["CNN"] == (58.8, 1.6)


def test_labels_and_tags() -> None:
    assert [R.beta_label(b) for b in (0, 1 / 3, 1)] == ["0", "1/3", "1"]
    assert R.beta_tag(1 / 3) == "b1-3"
    assert R.photons_tag(1e4) == "1e4" and R.photons_tag(3e5) == "3e5"


def test_closure_and_unknown_stage(tmp_path: Path) -> None:
    assert R._closure(["fig5"]) == ["dataset", "mvm", "train", "fig5"]
    assert R._closure(["alpha_scan"]) == ["mvm", "alpha_scan"]
    with pytest.raises(ValueError, match="unknown stage"):
        R.run(tiny_plan(), tmp_path, stages=["nope"], progress=False, log=lambda s: None)


# -- findings -----------------------------------------------------------------------------------
def _row(rec: str, r0: float, v: float, m: float, s: float) -> dict:
    return {
        "beta": "1/3",
        "r0_cm": r0,
        "v_ms": v,
        "reconstructor": rec,
        "strehl_mean_pct": m,
        "strehl_std_pct": s,
        "alpha": 0.1,
    }


def test_findings_pass_on_the_papers_own_numbers() -> None:
    rows = []
    for (r0, v), recs in R.PAPER_TABLE2["1/3"].items():
        for rec, (m, s) in recs.items():
            rows.append(_row(rec, r0, v, m, s))
        rows.append(_row(R.MVM_TUNED, r0, v, *recs["MVM"]))
    f = check_findings(rows)
    assert f["pass"], [c for c in f["claims"] if not c["pass"]]
    assert len(f["claims"]) == 5


def test_findings_fail_when_cnn_mvm_is_worse() -> None:
    rows = []
    for (r0, v), recs in R.PAPER_TABLE2["1/3"].items():
        for rec, (m, s) in recs.items():
            rows.append(_row(rec, r0, v, m, s))
    # CNN+MVM 10 points below MVM at r0 = 10, v = 5; CNN above MVM at r0 = 20, v = 0.
    for r in rows:
        if r["reconstructor"] == R.CNN_MVM and (r["r0_cm"], r["v_ms"]) == (10, 5):
            r["strehl_mean_pct"] = 42.0
        if r["reconstructor"] == R.CNN and (r["r0_cm"], r["v_ms"]) == (20, 0):
            r["strehl_mean_pct"] = 90.0
    f = check_findings(rows)
    by = {c["id"]: c for c in f["claims"]}
    assert not f["pass"]
    assert not by["cnn_mvm_ge_mvm"]["pass"]
    assert not by["cnn_mvm_gt_mvm_bad_seeing"]["pass"]
    assert not by["cnn_lt_mvm_good_seeing"]["pass"]
    bad = [d for d in by["cnn_mvm_ge_mvm"]["details"] if not d["pass"]]
    assert [(d["r0_cm"], d["v_ms"]) for d in bad] == [(10, 5)]


# -- tasks --------------------------------------------------------------------------------------
def test_loop_task_is_idempotent_and_matches_closed_loop(tmp_path: Path) -> None:
    cfg = nlwfs.Config.preset("quick", **TINY_CONFIG)
    mvm = nlwfs.Mvm.calibrate(nlwfs.Simulator(cfg), seed=0, n_val=64)
    mvm.save(tmp_path / "m.safetensors")
    lcfg = cfg.replace(r0_m=0.2, wind_ms=5.0, iterations=20)
    task = {
        "id": "t",
        "config": lcfg.to_json(),
        "runs": 2,
        "seed": 3,
        "photons": None,
        "last": 5,
        "rec": {"kind": "mvm", "mvm": str(tmp_path / "m.safetensors")},
        "out": str(tmp_path / "t.npz"),
    }
    r1 = R.loop_task(task)
    # The loop tasks apply the MVM at LOOP_MVM_PRECISION unless the spec names one.
    assert r1["mvm_precision"] == R.LOOP_MVM_PRECISION == "int16-factored"
    fast = nlwfs.Mvm.load(tmp_path / "m.safetensors", precision=R.LOOP_MVM_PRECISION)
    ref = nlwfs.closed_loop(lcfg, fast, runs=2, seed=3, progress=False)
    assert r1["summary"]["strehl_mean_pct"] == pytest.approx(
        ref.summary(last=5)["strehl_mean_pct"], rel=1e-6
    )
    t32 = {
        **task,
        "rec": {**task["rec"], "precision": "fp32"},
        "out": str(tmp_path / "t32.npz"),
    }
    r32 = R.loop_task(t32)
    assert r32["mvm_precision"] == "fp32"
    ref32 = nlwfs.closed_loop(lcfg, mvm, runs=2, seed=3, progress=False)
    assert r32["summary"]["strehl_mean_pct"] == pytest.approx(
        ref32.summary(last=5)["strehl_mean_pct"], rel=1e-6
    )
    assert abs(r32["summary"]["strehl_mean_pct"] - r1["summary"]["strehl_mean_pct"]) < 0.5
    with np.load(tmp_path / "t.npz") as z:
        assert z["strehl"].shape == (2, 20)
    mtime = os.stat(tmp_path / "t.npz").st_mtime_ns
    assert R.loop_task(task) == r1  # read back, not recomputed
    assert os.stat(tmp_path / "t.npz").st_mtime_ns == mtime
    # Another alpha is another reconstructor.
    t2 = {
        **task,
        "rec": {"kind": "mvm_alpha", "mvm": task["rec"]["mvm"], "alpha": mvm.alpha * 100},
        "out": str(tmp_path / "t2.npz"),
    }
    r2 = R.loop_task(t2)
    assert r2["summary"]["strehl_mean_pct"] != r1["summary"]["strehl_mean_pct"]


# -- the whole chain ----------------------------------------------------------------------------
@needs_training
def test_chain_writes_report_figures_and_numbers(chain: tuple[Path, R.RunResult, float]) -> None:
    out, res, seconds = chain
    assert seconds < 120, f"the tiny chain took {seconds:.0f} s"
    assert all(v == "ran" for v in res.status.values()), res.status
    assert list(res.status) == [s.name for s in R.STAGES]
    report = (out / "report.md").read_text()
    for heading in (
        "## Table 2",
        "## Fig. 5",
        "## Fig. 7",
        "## Findings",
        "## Timings",
        "alpha scan",
        "Closing note",
    ):
        assert heading in report, heading
    # Paper values beside ours, and the alphas.
    assert "[86.2 +- 0.5]" in report or "[83.8 +- 0.6]" in report
    assert "paper-rule alpha" in report and "tuned alpha" in report
    for f in ("fig5.png", "table2_b1-3.png", "fig7.png", "alpha_scan.png", "training.png"):
        data = (out / "figures" / f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, f
    for f in ("fig5", "table2", "fig7", "alpha_scan", "training", "timings", "paper_table2"):
        lines = (out / "csv" / f"{f}.csv").read_text().splitlines()
        assert len(lines) > 1, f
    results = json.loads((out / "results.json").read_text())
    t2 = results["table2"]
    # 2 conditions x {MVM, tuned MVM, CNN, CNN+MVM}.
    assert {(r["r0_cm"], r["reconstructor"]) for r in t2} == {
        (r0, rec) for r0 in (20.0, 10.0) for rec in (R.MVM, R.MVM_TUNED, R.CNN, R.CNN_MVM)
    }
    for r in t2:
        assert 0.0 <= r["strehl_mean_pct"] <= 100.0 and r["runs"] == 2 and r["iterations"] == 24
        assert r["alpha"] is not None or r["reconstructor"] == R.CNN
    # Fig. 7: 1e4 from its own stage, 1e6 from Table 2.
    assert {r["photons"] for r in results["fig7"]} == {1e4, 1e6}
    assert len(results["fig5"]) == 2 * 3  # 2 RMS levels x 3 reconstructors
    assert results["findings"]["claims"] and res.findings["claims"]
    # The paper-rule alpha of the MVM at 1e4 photons is larger than at 1e6 (more noise).
    alphas = {k: v["alpha"] for k, v in results["mvm"].items()}
    assert alphas["1/3@1e4"] > alphas["1/3"]


@needs_training
def test_rerun_skips_every_stage(chain: tuple[Path, R.RunResult, float]) -> None:
    out, _res, _ = chain
    before = stamps(out)
    report_mtime = os.stat(out / "report.md").st_mtime_ns
    t0 = time.perf_counter()
    res = R.run(tiny_plan(), out, workers=2, progress=False, log=lambda s: None)
    assert time.perf_counter() - t0 < 10
    assert set(res.status.values()) == {"skipped"}
    assert stamps(out) == before
    assert os.stat(out / "report.md").st_mtime_ns == report_mtime


@needs_training
def test_force_redoes_the_stage_and_downstream(chain: tuple[Path, R.RunResult, float]) -> None:
    out, _res, _ = chain
    before = stamps(out)
    t2_before = json.loads((out / "table2" / "results.json").read_text())["rows"]
    res = R.run(
        tiny_plan(), out, force=["alpha_scan"], workers=2, progress=False, log=lambda s: None
    )
    assert res.status == {
        "dataset": "skipped",
        "mvm": "skipped",
        "train": "skipped",
        "fig5": "skipped",
        "fitting": "skipped",
        "alpha_scan": "ran",
        "table2": "ran",
        "fig7": "ran",
        "outer_scale": "skipped",
        "report": "ran",
    }
    after = stamps(out)
    for s in ("dataset", "mvm", "train", "fig5", "fitting", "outer_scale"):
        assert after[s] == before[s]
    for s in ("alpha_scan", "table2", "fig7", "report"):
        assert after[s]["run_id"] != before[s]["run_id"]
    # A forced stage with the same inputs gives the same numbers (seeded).
    t2_after = json.loads((out / "table2" / "results.json").read_text())["rows"]
    assert {(r["task"], r["reconstructor"]): r["strehl_mean_pct"] for r in t2_after} == {
        (r["task"], r["reconstructor"]): r["strehl_mean_pct"] for r in t2_before
    }


@needs_training
def test_interrupted_grid_resumes_finished_tasks(chain: tuple[Path, R.RunResult, float]) -> None:
    out, _res, _ = chain
    tasks = sorted((out / "table2" / "tasks").glob("*.npz"))
    assert len(tasks) >= 6
    keep, drop = tasks[0], tasks[1]
    keep_mtime = os.stat(keep).st_mtime_ns
    drop.unlink()
    # Simulate a run killed during table2: no stamp, a pending marker with the same inputs.
    st = R._BY_NAME["table2"]
    h = R._hash(R.stage_inputs(tiny_plan(), out, st))
    (out / "stages" / "table2.stamp.json").unlink()
    R.atomic_write_json(out / "stages" / "table2.pending.json", {"inputs_hash": h})
    res = R.run(tiny_plan(), out, stages=["table2"], workers=1, progress=False, log=lambda s: None)
    assert res.status["table2"] == "resumed"
    assert os.stat(keep).st_mtime_ns == keep_mtime  # not redone
    assert drop.exists()


@needs_training
def test_cnn_backends_agree(chain: tuple[Path, R.RunResult, float]) -> None:
    """The numpy oracle (tests/numpy_cnn.py) and nlwfs.Reconstructor compute the same network."""
    from numpy_cnn import NumpyCNN

    out, _res, _ = chain
    mvm = str(out / "mvm" / "b1-3.safetensors")
    model = str(out / "models" / "b1-3_cnn_mvm.safetensors")
    a = NumpyCNN(model, mvm=mvm)
    b = nlwfs.Reconstructor.load(model, mvm=mvm)
    cfg = nlwfs.Mvm.load(mvm).config
    sim = nlwfs.Simulator(cfg)
    c = np.random.default_rng(0).normal(0, 0.3, (3, sim.num_actuators)).astype(np.float32)
    frames = sim.measure_batch(c, photons=1e6, seed=0)
    np.testing.assert_allclose(
        a.reconstruct_batch(frames), b.reconstruct_batch(frames), atol=2e-5, rtol=1e-4
    )


def test_cli_registers_reproduce_and_presets(capsys: pytest.CaptureFixture[str]) -> None:
    from nlwfs.cli import build_parser, main

    args = build_parser().parse_args(
        [
            "reproduce",
            "--preset",
            "paper",
            "--force",
            "train",
            "--force",
            "fig5",
            "--stages",
            "fig5,report",
            "--workers",
            "1",
        ]
    )
    assert args.preset == "paper" and args.force == ["train", "fig5"] and args.workers == 1
    assert main(["presets"]) == 0
    text = capsys.readouterr().out
    assert "reproduce:" in text and "expected run time" in text and "one GPU" in text


@needs_training
def test_changed_config_invalidates_everything(chain: tuple[Path, R.RunResult, float]) -> None:
    out, _res, _ = chain
    plan = tiny_plan()
    # Only the stages before training: a new photon count changes every config hash.
    changed = plan.replace(config_overrides={**plan.config_overrides, "photons": 5e5})
    res = R.run(changed, out, stages=["mvm"], progress=False, log=lambda s: None)
    assert res.status == {"mvm": "ran"}
    # A changed plan entry invalidates only the stages that use it.
    res = R.run(
        plan.replace(fig5_wavefronts=3), out, stages=["dataset"], progress=False, log=lambda s: None
    )
    assert res.status == {"dataset": "skipped"}
    inputs = {s.name: R._hash(R.stage_inputs(plan, out, s)) for s in R.STAGES}
    moved = {
        s.name: R._hash(R.stage_inputs(plan.replace(fig5_wavefronts=3), out, s)) for s in R.STAGES
    }
    assert [k for k in inputs if inputs[k] != moved[k]] == ["fig5"]
    # Train is now stale (its mvm upstream has a new run id).
    assert (
        R._hash(R.stage_inputs(changed, out, R._BY_NAME["train"]))
        != json.loads((out / "stages" / "train.stamp.json").read_text())["inputs_hash"]
    )


def test_one_run_per_output_folder(tmp_path: Path) -> None:
    with R._lock(tmp_path):
        with pytest.raises(RuntimeError, match="another nlwfs reproduce"):
            R.run(tiny_plan(), tmp_path, stages=["mvm"], progress=False, log=lambda s: None)
    assert not (tmp_path / "mvm").exists()


def test_training_device_choice(monkeypatch) -> None:
    """Plan.device: cpu trains on the cores; auto asks torch (in a subprocess) for CUDA GPUs;
    an explicit CUDA device that is not there is refused by name."""
    assert R._cuda_devices("cpu") == []
    with pytest.raises(ValueError, match="device must be"):
        R._cuda_devices("gpu")

    class Done:
        def __init__(self, out: str) -> None:
            self.returncode, self.stdout = 0, out

    monkeypatch.setattr(R.subprocess, "run", lambda *a, **k: Done("0\n"))
    assert R._cuda_devices("auto") == []
    with pytest.raises(ValueError, match="no CUDA GPU"):
        R._cuda_devices("cuda")
    monkeypatch.setattr(R.subprocess, "run", lambda *a, **k: Done("2\n"))
    assert R._cuda_devices("auto") == ["cuda:0", "cuda:1"]
    assert R._cuda_devices("cuda:1") == ["cuda:1"]
    with pytest.raises(ValueError, match="only 2 CUDA"):
        R._cuda_devices("cuda:2")


def test_plan_settings_from_the_command_line() -> None:
    p = R.plan_for("paper")
    q = p.with_setting("epochs=30").with_setting("eps=1").with_setting("precision=fp32")
    assert (q.epochs, q.eps, q.precision) == (30, 1.0, "fp32") and isinstance(q.eps, float)
    ho = q.with_setting('dataset_highorder={"fraction": 0.25, "r0_range_m": [0.1, 0.4]}')
    assert ho.dataset_highorder == {"fraction": 0.25, "r0_range_m": [0.1, 0.4]}
    assert ho.with_setting("dataset_highorder=null").dataset_highorder is None
    assert p.with_setting("outer_scale_check_m=null").outer_scale_check_m is None
    assert p.with_setting('modes=["cnn+mvm"]').modes == ("cnn+mvm",)
    with pytest.raises(ValueError, match="plan modes"):
        p.with_setting('modes=["cnn", "mlp"]')
    assert q.with_setting("fig7_photons=[1e4, 1e6]").fig7_photons == (1e4, 1e6)
    for bad, msg in [
        ("epochs=many", "expected an integer"),
        ("nope=1", "no plan field 'nope'"),
        ("preset=quick", "no plan field 'preset'"),
        ("epochs", "FIELD=VALUE"),
    ]:
        with pytest.raises(ValueError, match=msg):
            p.with_setting(bad)


# -- shipped models (nlwfs.shipped, --models) ----------------------------------------------------
@needs_training
def test_fitting_stage_reports_every_model(chain: tuple[Path, R.RunResult, float]) -> None:
    out, _res, _ = chain
    rows = json.loads((out / "fitting" / "results.json").read_text())["rows"]
    assert {r["reconstructor"] for r in rows} == {R.MVM, R.CNN, R.CNN_MVM}
    assert {r["r0_cm"] for r in rows} == {float("inf"), 40.0, 20.0, 10.0}
    assert all(r["screens"] == tiny_plan().fitting_screens for r in rows)
    report = (out / "report.md").read_text()
    assert "## Fitting-error test (loop safety)" in report and "Fitting-error test: " in report
    # The tiny plan is not the quick preset's: the report says which entries differ.
    assert "This run changed the preset's plan" in report and "`samples` = `192`" in report
    assert len((out / "csv" / "fitting.csv").read_text().splitlines()) == 1 + len(rows)
    results = json.loads((out / "results.json").read_text())
    assert len(results["fitting_check"]["rows"]) == 2 * 3  # CNN, CNN+MVM x 3 r0


@needs_training
def test_outer_scale_rows_pair_with_table2(chain: tuple[Path, R.RunResult, float]) -> None:
    out, _res, _ = chain
    rows = json.loads((out / "outer_scale" / "results.json").read_text())["rows"]
    plan = tiny_plan()
    assert {(r["r0_cm"], r["v_ms"]) for r in rows} == {(20.0, 5.0), (10.0, 5.0)}
    assert all(r["outer_scale_m"] == 1e4 and r["runs"] == plan.runs for r in rows)
    t2 = json.loads((out / "table2" / "results.json").read_text())["rows"]
    mvm = {r["r0_cm"]: r for r in t2 if r["reconstructor"] == R.MVM}
    # Another outer scale is another atmosphere (different low orders): different Strehls.
    assert all(r["per_run_pct"] != mvm[r["r0_cm"]]["per_run_pct"] for r in rows)
    report = (out / "report.md").read_text()
    assert "## Does the outer scale matter?" in report
    assert plan.replace(outer_scale_check_m=None).outer_scale_conditions() == []


@needs_training
def test_shipped_models_replace_training(
    chain: tuple[Path, R.RunResult, float], tmp_path: Path
) -> None:
    from nlwfs import shipped

    out, _res, _ = chain
    models = sorted((out / "models").glob("*.safetensors"))
    assert len(models) == 2
    folder = tmp_path / "shipped"
    man = shipped.pack(models, folder, preset="quick", trained_on="test machine")
    assert {(e["beta"], e["mode"]) for e in man["models"]} == {("1/3", "cnn"), ("1/3", "cnn+mvm")}
    assert all(e["history"] and (folder / e["history"]).is_file() for e in man["models"])
    assert shipped.load_manifest(folder)["folder"] == str(folder)

    # A fresh run with --models: nothing is trained, the models are the shipped bytes.
    run2 = tmp_path / "run2"
    logs: list[str] = []
    plan = tiny_plan(models=str(folder))
    t0 = time.perf_counter()
    res = R.run(plan, run2, stages=["train"], progress=False, log=logs.append)
    assert res.status["train"] == "ran"
    assert time.perf_counter() - t0 < 60
    assert not list((run2 / "models").glob("*.log")), "something was trained"
    for m in models:
        assert (run2 / "models" / m.name).read_bytes() == m.read_bytes()
    # The run's Table 2 with the shipped models equals the training run's (same bits in, same
    # seeds): the CNN+MVM rows of both.
    only = tiny_plan(models=str(folder), modes=("cnn+mvm",))
    res = R.run(only, tmp_path / "run5", progress=False, log=lambda s: None)
    t2a = json.loads((tmp_path / "run5" / "table2" / "results.json").read_text())["rows"]
    t2b = json.loads((out / "table2" / "results.json").read_text())["rows"]
    assert {r["reconstructor"] for r in t2a} == {R.MVM, R.MVM_TUNED, R.CNN_MVM}
    pick = {(r["r0_cm"], r["reconstructor"]): r["strehl_mean_pct"] for r in t2b}
    for r in t2a:
        assert r["strehl_mean_pct"] == pick[(r["r0_cm"], r["reconstructor"])]
    report = (tmp_path / "run5" / "report.md").read_text()
    assert "n/a (not run)" in report  # the CNN-alone claim
    done = json.loads((run2 / "models" / "b1-3_cnn_mvm.done.json").read_text())
    assert done["shipped"] == str(folder) and done["trained_on"] == "test machine"
    assert done["epochs"] == 2 and done["val_J"]
    assert any("shipped model" in line for line in logs)

    # Another MVM (here another alpha) under the same config: the cnn+mvm model is refused.
    run3 = tmp_path / "run3"
    R.run(plan, run3, stages=["mvm"], progress=False, log=lambda s: None)
    mvm_file = run3 / "mvm" / "b1-3.safetensors"
    base = nlwfs.Mvm.load(mvm_file)
    mvm_file.unlink()
    nlwfs.Mvm.from_interaction_matrix(base.interaction_matrix, base.alpha * 10, base.config).save(
        mvm_file
    )
    with pytest.raises(shipped.ShippedModelError, match="MVM with matrix SHA-256"):
        R.run(plan, run3, stages=["train"], progress=False, log=lambda s: None)
    # Another config: refused by hash.
    other = plan.replace(config_overrides={**plan.config_overrides, "photons": 5e5})
    with pytest.raises(shipped.ShippedModelError, match="trained for config"):
        R.run(other, tmp_path / "run4", stages=["train"], progress=False, log=lambda s: None)
    # A damaged file is named.
    f = folder / "b1-3_cnn.safetensors"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(shipped.ShippedModelError, match="b1-3_cnn.safetensors: SHA-256"):
        shipped.load_manifest(folder)


def test_models_folder_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from nlwfs import shipped
    from nlwfs.cli import main

    with pytest.raises(FileNotFoundError, match="does not exist"):
        shipped.load_manifest(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="no manifest.json"):
        shipped.load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text('{"format": "other"}')
    with pytest.raises(ValueError, match="not an nlwfs models manifest"):
        shipped.load_manifest(tmp_path)
    (tmp_path / "x.safetensors").write_bytes(b"\x00" * 16)
    with pytest.raises(ValueError, match="not a safetensors file"):
        shipped.model_metadata(tmp_path / "x.safetensors")
    assert main(["reproduce", "--models", str(tmp_path / "nope"), "--stages", "mvm"]) == 2
    assert "models folder" in capsys.readouterr().err
