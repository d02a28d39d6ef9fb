"""The report of ``nlwfs reproduce``: ``report.md``, PNG figures, CSV and JSON of every number,
and the automatic check of the paper's findings.

Inputs are the stage results under the run folder (``fig5/results.json``,
``alpha_scan/results.json``, ``table2/results.json`` + ``table2/tasks/*.npz`` for the time series,
``fig7/results.json``) and the stage stamps (timings, MVM alphas, training summaries). Figures are
drawn on Agg canvases (no pyplot global state).

Findings (Landman & Haffert 2020, section 3.5), checked on Table 2:

1. CNN+MVM >= MVM in every condition, within the run-to-run spread: mean(CNN+MVM) >=
   mean(MVM) - max(std(CNN+MVM), std(MVM)), std being the std over runs of each run's mean
   Strehl (the table's +- figure).
2. CNN+MVM clearly higher than MVM at r0 <= 10 cm with wind (v > 0): the gain exceeds the
   run-to-run spread, mean(CNN+MVM) - mean(MVM) > max(std(CNN+MVM), std(MVM)).
3. CNN alone below MVM at good seeing (r0 = 20 cm, every v): mean(CNN) < mean(MVM).

Each is checked against the MVM with the paper's alpha rule (the claim as the paper makes it) and,
for 1 and 2, also against the best-tuned MVM (closed-loop alpha scan), as the project rule asks.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._io import atomic_write_bytes, atomic_write_json
from .cpu import machine_info
from .reproduce import (
    CNN,
    CNN_MVM,
    MVM,
    MVM_TUNED,
    PAPER_TABLE2,
    Plan,
    _fmt_s,
    _read_json,
    beta_label,
    beta_tag,
)

__all__ = ["check_findings", "write_report"]

RECS = (MVM, MVM_TUNED, CNN, CNN_MVM)
COLORS = {MVM: "tab:blue", MVM_TUNED: "tab:cyan", CNN: "tab:orange", CNN_MVM: "tab:green"}


# -- findings ---------------------------------------------------------------------------------
def _index(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, float, float, str], dict]:
    return {(r["beta"], float(r["r0_cm"]), float(r["v_ms"]), r["reconstructor"]): r for r in rows}


def _conds(rows: Sequence[dict[str, Any]]) -> list[tuple[str, float, float]]:
    seen: dict[tuple[str, float, float], None] = {}
    for r in rows:
        seen[(r["beta"], float(r["r0_cm"]), float(r["v_ms"]))] = None
    return sorted(seen, key=lambda k: (_beta_value(k[0]), -k[1], k[2]))


def _beta_value(label: str) -> float:
    if "/" in label:
        a, b = label.split("/")
        return float(a) / float(b)
    return float(label)


def check_findings(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Check the paper's three findings on Table 2 rows (see the module docstring). Returns
    ``{"claims": [{"claim", "pass", "details": [...]}, ...], "pass": bool}``."""
    ix = _index(rows)
    claims = []

    def cmp(beta: str, r0: float, v: float, a: str, b: str) -> dict[str, Any] | None:
        ra, rb = ix.get((beta, r0, v, a)), ix.get((beta, r0, v, b))
        if ra is None or rb is None:
            return None
        d = ra["strehl_mean_pct"] - rb["strehl_mean_pct"]
        spread = max(ra["strehl_std_pct"], rb["strehl_std_pct"])
        pa, pb = np.asarray(ra.get("per_run_pct") or []), np.asarray(rb.get("per_run_pct") or [])
        paired_se = float("nan")
        if pa.size == pb.size and pa.size > 1:
            paired_se = float(np.std(pa - pb, ddof=1) / math.sqrt(pa.size))
        return {
            "beta": beta,
            "r0_cm": r0,
            "v_ms": v,
            "a": a,
            "b": b,
            "a_pct": ra["strehl_mean_pct"],
            "b_pct": rb["strehl_mean_pct"],
            "a_std": ra["strehl_std_pct"],
            "b_std": rb["strehl_std_pct"],
            "diff_pct": d,
            "spread_pct": spread,
            "paired_se_pct": paired_se,
            "b_alpha": rb.get("alpha"),
        }

    conds = _conds(rows)
    for ref in (MVM, MVM_TUNED):
        det = [c for c in (cmp(b, r, v, CNN_MVM, ref) for b, r, v in conds) if c]
        for c in det:
            c["pass"] = c["diff_pct"] >= -c["spread_pct"]
        claims.append(
            {
                "id": f"cnn_mvm_ge_{'mvm' if ref == MVM else 'tuned_mvm'}",
                "claim": f"CNN+MVM >= {ref} in every Table 2 condition (within the run-to-run "
                "spread)",
                "pass": _verdict(det),
                "details": det,
            }
        )
    for ref in (MVM, MVM_TUNED):
        det = [
            c for c in (cmp(b, r, v, CNN_MVM, ref) for b, r, v in conds if r <= 10.0 and v > 0) if c
        ]
        for c in det:
            c["pass"] = c["diff_pct"] > c["spread_pct"]
        claims.append(
            {
                "id": f"cnn_mvm_gt_{'mvm' if ref == MVM else 'tuned_mvm'}_bad_seeing",
                "claim": f"CNN+MVM clearly higher than {ref} at r0 <= 10 cm with wind (gain > "
                "run-to-run spread)",
                "pass": _verdict(det),
                "details": det,
            }
        )
    det = [c for c in (cmp(b, r, v, CNN, MVM) for b, r, v in conds if r >= 20.0) if c]
    for c in det:
        c["pass"] = c["diff_pct"] < 0
    claims.append(
        {
            "id": "cnn_lt_mvm_good_seeing",
            "claim": "CNN alone below MVM at good seeing (r0 = 20 cm)",
            "pass": _verdict(det),
            "details": det,
        }
    )
    # Order as in the issue: 1 (paper alpha), 2 (paper alpha), 3; then the tuned variants.
    order = [0, 2, 4, 1, 3]
    claims = [claims[i] for i in order]
    main = [c for c in claims if "tuned" not in c["id"] and c["pass"] is not None]
    return {"claims": claims, "pass": bool(main) and all(c["pass"] for c in main)}


def _plan_changes(plan: Plan) -> dict[str, Any]:
    """The plan entries that differ from the preset's own plan (``nlwfs.reproduce.PLANS``)."""
    from .reproduce import PLANS

    ref = PLANS.get(plan.preset)
    if ref is None:
        return {}
    a, b = plan.to_dict(), ref.to_dict()
    skip = {"description", "device", "models"}
    return {k: a[k] for k in a if k not in skip and a[k] != b.get(k)}


def _verdict(details: Sequence[dict[str, Any]]) -> bool | None:
    """A claim holds when it holds in every condition; None when no condition could be checked
    (e.g. the CNN alone was not trained: ``Plan.modes``)."""
    return all(d["pass"] for d in details) if details else None


def _verdict_s(v: bool | None) -> str:
    return "n/a (not run)" if v is None else "PASS" if v else "FAIL"


# -- CSV / JSON -------------------------------------------------------------------------------
def _write_csv(path: Path, rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(columns)
    for r in rows:
        vals = []
        for c in columns:
            v = r.get(c)
            if isinstance(v, float):
                v = f"{v:.6g}"
            elif isinstance(v, list | dict):
                v = json.dumps(v)
            vals.append("" if v is None else v)
        w.writerow(vals)
    atomic_write_bytes(path, buf.getvalue().encode())


# -- figures ----------------------------------------------------------------------------------
def _figure(w: float, h: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())


def _fig5_plot(rows: Sequence[dict[str, Any]], path: Path) -> None:
    betas = sorted({r["beta"] for r in rows}, key=_beta_value)
    fig = _figure(4.2 * max(1, len(betas)), 3.8)
    for k, b in enumerate(betas):
        ax = fig.add_subplot(1, len(betas), k + 1)
        for rec in (MVM, CNN, CNN_MVM):
            rr = sorted(
                (r for r in rows if r["beta"] == b and r["reconstructor"] == rec),
                key=lambda r: r["rms_rad"],
            )
            if not rr:
                continue
            x = [r["rms_rad"] for r in rr]
            ax.plot(
                x,
                [r["relative_residual_mean"] for r in rr],
                "o-",
                ms=3,
                label=rec,
                color=COLORS[rec],
            )
            ax.fill_between(
                x,
                [r["relative_residual_p16"] for r in rr],
                [r["relative_residual_p84"] for r in rr],
                color=COLORS[rec],
                alpha=0.15,
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"beta = {b}")
        ax.set_xlabel("input RMS (rad, per actuator)")
        if k == 0:
            ax.set_ylabel("relative residual RMS")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def _load_series(task_path: Path) -> np.ndarray | None:
    try:
        with np.load(task_path) as z:
            return np.asarray(z["strehl"], dtype=np.float64)
    except (OSError, KeyError, ValueError):
        return None


def _table2_plot(
    out: Path, rows: Sequence[dict[str, Any]], beta: str, path: Path, loop_hz: float
) -> None:
    conds = [c for c in _conds(rows) if c[0] == beta]
    r0s = sorted({c[1] for c in conds}, reverse=True)
    vs = sorted({c[2] for c in conds})
    fig = _figure(3.6 * len(vs), 2.9 * len(r0s))
    ix = _index(rows)
    for i, r0 in enumerate(r0s):
        for j, v in enumerate(vs):
            ax = fig.add_subplot(len(r0s), len(vs), i * len(vs) + j + 1)
            tuned = ""
            for rec in RECS:
                row = ix.get((beta, r0, v, rec))
                if row is None or row.get("same_as"):
                    continue
                s = _load_series(out / "table2" / "tasks" / f"{row['task']}.npz")
                if s is None:
                    continue
                t = np.arange(s.shape[1]) / loop_hz * 1e3
                lab = rec if rec != MVM_TUNED else "MVM, tuned alpha"
                if rec == MVM_TUNED:
                    tuned = f", tuned alpha {row['alpha']:.2g}"
                ax.plot(t, 100 * s.mean(axis=0), lw=1, color=COLORS[rec], label=lab)
                lo, hi = np.percentile(100 * s, [16, 84], axis=0)
                ax.fill_between(t, lo, hi, color=COLORS[rec], alpha=0.18, lw=0)
            ax.set_title(f"beta {beta}, r0 {r0:g} cm, v {v:g} m/s{tuned}", fontsize=9)
            ax.set_ylim(0, 100)
            if i == len(r0s) - 1:
                ax.set_xlabel("time (ms)")
            if j == 0:
                ax.set_ylabel("Strehl (%)")
            ax.grid(True, alpha=0.3)
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)


def _fig7_plot(rows: Sequence[dict[str, Any]], path: Path) -> None:
    conds = sorted({(float(r["r0_cm"]), float(r["v_ms"])) for r in rows}, reverse=True)
    fig = _figure(4.5 * max(1, len(conds)), 3.8)
    for k, (r0, v) in enumerate(conds):
        ax = fig.add_subplot(1, len(conds), k + 1)
        for rec in (MVM, MVM_TUNED, CNN_MVM):
            rr = sorted(
                (
                    r
                    for r in rows
                    if float(r["r0_cm"]) == r0
                    and float(r["v_ms"]) == v
                    and r["reconstructor"] == rec
                ),
                key=lambda r: r["photons"],
            )
            if not rr:
                continue
            ax.errorbar(
                [r["photons"] for r in rr],
                [r["strehl_mean_pct"] for r in rr],
                yerr=[r["strehl_std_pct"] for r in rr],
                fmt="o-",
                ms=3,
                capsize=2,
                color=COLORS[rec],
                label=rec,
            )
        ax.set_xscale("log")
        ax.set_title(f"r0 {r0:g} cm, v {v:g} m/s")
        ax.set_xlabel("photons per frame")
        if k == 0:
            ax.set_ylabel("Strehl (%), last 100 iterations")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def _alpha_plot(rows: Sequence[dict[str, Any]], path: Path) -> None:
    betas = sorted({r["beta"] for r in rows}, key=_beta_value)
    fig = _figure(4.5 * max(1, len(betas)), 3.8)
    for k, b in enumerate(betas):
        ax = fig.add_subplot(1, len(betas), k + 1)
        for cond in sorted({r["condition"] for r in rows if r["beta"] == b}):
            rr = sorted((r for r in rows if r["condition"] == cond), key=lambda r: r["alpha"])
            r0 = rr[0]
            lab = f"r0 {r0['r0_cm']:g}, v {r0['v_ms']:g}, {r0['photons']:.0e} ph"
            ax.plot(
                [r["alpha_factor"] for r in rr],
                [r["strehl_mean_pct"] for r in rr],
                "o-",
                ms=2,
                lw=1,
                label=lab,
            )
        ax.axvline(1.0, color="k", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.set_title(f"alpha scan, beta {b}")
        ax.set_xlabel("alpha / paper-rule alpha")
        ax.set_ylabel("Strehl (%)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=5, ncol=2)
    fig.tight_layout()
    _save(fig, path)


def _training_plot(train: dict[str, Any], path: Path) -> None:
    modes = [m for m in ("cnn", "cnn+mvm") if any(i.get("mode") == m for i in train.values())]
    fig = _figure(4 * len(modes) or 4, 3.8)
    for k, mode in enumerate(modes):
        ax = fig.add_subplot(1, len(modes), k + 1)
        for _key, info in sorted(train.items()):
            if info.get("mode") != mode or not info.get("val_J"):
                continue
            ep = np.arange(1, len(info["val_J"]) + 1)
            (ln,) = ax.plot(ep, info["val_J"], "o-", ms=3, label=f"beta {info['beta']}")
            ax.axhline(info["baseline_J"], color=ln.get_color(), ls="--", lw=0.8)
        base = "MVM alone" if mode == "cnn+mvm" else "zero output"
        ax.set_title(f"{mode}: validation J (dashed: {base})")
        ax.set_xlabel("epoch")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


# -- machine ----------------------------------------------------------------------------------
#: The fitting-error target (issue #21): a model's response at most this many times the MVM's.
FITTING_MAX_RATIO = 2.0


def check_fitting(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Each model's fitting-error response against the MVM's at the same beta and r0 (rows of
    ``nlwfs.fitting.fitting_error_response`` with ``beta`` and ``r0_cm``; the noise-only rows,
    ``r0_cm = inf``, are not judged). Passes when every ratio is at most
    :data:`FITTING_MAX_RATIO`."""
    mvm = {
        (r["beta"], float(r["r0_cm"])): r["response_rms_rad"]
        for r in rows
        if r["reconstructor"] == MVM
    }
    out = []
    for r in rows:
        key = (r["beta"], float(r["r0_cm"]))
        if r["reconstructor"] == MVM or not math.isfinite(key[1]) or key not in mvm:
            continue
        ratio = r["response_rms_rad"] / max(mvm[key], 1e-12)
        out.append(
            {
                "beta": r["beta"],
                "r0_cm": key[1],
                "reconstructor": r["reconstructor"],
                "ratio": ratio,
                "pass": ratio <= FITTING_MAX_RATIO,
            }
        )
    return {
        "rows": out,
        "pass": bool(out) and all(o["pass"] for o in out),
        "worst_ratio": max((o["ratio"] for o in out), default=float("nan")),
        "max_ratio": FITTING_MAX_RATIO,
    }


def _fitting_section(add: Callable[[str], None], rows: list, check: dict, plan: Plan) -> None:
    add("## Fitting-error test (loop safety)\n")
    add(
        f"DM-space response (phase RMS of DM(c_hat) over the pupil, piston removed, rad) to "
        f"pure fitting error: {plan.fitting_screens} von Karman screens per r0 with everything "
        "the DM can fit removed (`nlwfs.fitting.fitting_error_response`), sensed with a flat DM "
        "and the configured photon noise. The right answer is zero; the row `flat` is the "
        "noise-only response. Every closed-loop residual carries this error, so a model that "
        f"answers it strongly feeds the loop a spurious command. Target: at most "
        f"{FITTING_MAX_RATIO:g}x the MVM's response.\n"
    )
    ratios = {(o["beta"], o["r0_cm"], o["reconstructor"]): o for o in check["rows"]}
    recs = [x for x in (MVM, CNN, CNN_MVM) if any(r["reconstructor"] == x for r in rows)]
    for b in sorted({r["beta"] for r in rows}, key=_beta_value):
        add(f"beta = {b}\n")
        head = " | ".join(f"{x} (rad)" for x in recs)
        add(f"| r0 (cm) | fitting error (rad) | {head} | ratios to MVM |")
        add("|---|---|" + "---|" * len(recs) + "---|")
        for r0 in sorted({float(r["r0_cm"]) for r in rows if r["beta"] == b}, reverse=True):
            sel = {
                r["reconstructor"]: r for r in rows if r["beta"] == b and float(r["r0_cm"]) == r0
            }
            fit = next(iter(sel.values()))["fitting_phase_rms_rad"]
            vals = " | ".join(
                f"{sel[x]['response_rms_rad']:.3f}" if x in sel else "-" for x in recs
            )
            rat = ", ".join(
                f"{x} {ratios[(b, r0, x)]['ratio']:.2f}x"
                + ("" if ratios[(b, r0, x)]["pass"] else " **FAIL**")
                for x in recs
                if (b, r0, x) in ratios
            )
            label = "flat" if not math.isfinite(r0) else f"{r0:g}"
            add(f"| {label} | {fit:.3f} | {vals} | {rat or '-'} |")
        add("")


def _outer_scale_section(
    add: Callable[[str], None], outer: list[dict[str, Any]], t2: list[dict[str, Any]], cfg: Any
) -> None:
    """The MVM rows of Table 2 beside the same runs with another outer scale."""
    l0s = sorted({float(r["outer_scale_m"]) for r in outer})
    add("## Does the outer scale matter? MVM rows with another L0\n")
    add(
        f"The paper-rule MVM of Table 2 (outer scale L0 = {cfg.outer_scale_m:g} m, this "
        f"preset's) against the same runs and seeds with L0 = "
        f"{', '.join(f'{x:g}' for x in l0s)} m (the paper used hcipy's defaults). Paired "
        "difference: mean over runs of (other L0 - this L0), with its standard error.\n"
    )
    base = {
        (r["beta"], float(r["r0_cm"]), float(r["v_ms"])): r for r in t2 if r["reconstructor"] == MVM
    }
    add(f"| beta | r0 (cm) | v (m/s) | L0 = {cfg.outer_scale_m:g} m | L0 = other | difference |")
    add("|---|---|---|---|---|---|")
    for r in sorted(outer, key=lambda r: (_beta_value(r["beta"]), -r["r0_cm"], r["v_ms"])):
        b = base.get((r["beta"], float(r["r0_cm"]), float(r["v_ms"])))
        if b is None:
            continue
        d = "-"
        pa = np.asarray(r.get("per_run_pct") or [])
        pb = np.asarray(b.get("per_run_pct") or [])
        if pa.size == pb.size and pa.size > 1:
            diff = pa - pb
            d = f"{diff.mean():+.1f} +- {diff.std(ddof=1) / math.sqrt(diff.size):.1f}"
        add(
            f"| {r['beta']} | {r['r0_cm']:g} | {r['v_ms']:g} | "
            f"{_pm(b['strehl_mean_pct'], b['strehl_std_pct'])} | "
            f"{_pm(r['strehl_mean_pct'], r['strehl_std_pct'])} (L0 {r['outer_scale_m']:g} m) | "
            f"{d} |"
        )
    add("")


# -- report -----------------------------------------------------------------------------------
def _pm(m: float | None, s: float | None) -> str:
    if m is None or (isinstance(m, float) and math.isnan(m)):
        return "-"
    return f"{m:.1f} +- {s:.1f}"


def _alpha_s(a: Any) -> str:
    return "-" if a is None else f"{float(a):.3g}"


def write_report(out: Path, plan: Plan, stamps: dict[str, Any]) -> dict[str, Any]:
    """Write ``report.md``, ``figures/*.png``, ``csv/*.csv`` and ``results.json`` under ``out``;
    return a summary with the findings."""
    out = Path(out)
    cfg = plan.base_config()
    fig5 = (_read_json(out / "fig5" / "results.json") or {}).get("rows", [])
    fitting = (_read_json(out / "fitting" / "results.json") or {}).get("rows", [])
    outer = (_read_json(out / "outer_scale" / "results.json") or {}).get("rows", [])
    fit_check = check_fitting(fitting)
    scan = _read_json(out / "alpha_scan" / "results.json") or {"rows": [], "best": {}}
    t2 = (_read_json(out / "table2" / "results.json") or {}).get("rows", [])
    f7 = (_read_json(out / "fig7" / "results.json") or {}).get("rows", [])
    mvms = ((stamps.get("mvm") or {}).get("summary")) or {}
    train = ((stamps.get("train") or {}).get("summary")) or {}
    # Fig. 7 at the configured flux comes from Table 2 (same conditions, seeds, reconstructors).
    f7_all = list(f7)
    f7_conds = {(float(r), float(v)) for r, v in plan.fig7_conditions}
    for r in t2:
        if (
            r["beta"] == beta_label(plan.fig7_beta)
            and (float(r["r0_cm"]), float(r["v_ms"])) in f7_conds
            and r["reconstructor"] in (MVM, MVM_TUNED, CNN_MVM)
            and any(math.isclose(p, cfg.photons) for p in plan.fig7_photons)
        ):
            f7_all.append({**r, "from": "table2"})
    findings = check_findings(t2) if t2 else {"claims": [], "pass": False}
    machine = machine_info()
    backends = sorted(
        {r.get("backend", "?") for r in t2 + f7}
        | set((_read_json(out / "fig5" / "results.json") or {}).get("backend", []))
    )

    # CSV / JSON
    csvd = out / "csv"
    _write_csv(
        csvd / "fig5.csv",
        fig5,
        [
            "beta",
            "rms_rad",
            "input_phase_rms_rad",
            "reconstructor",
            "relative_residual_mean",
            "relative_residual_std",
            "relative_residual_p16",
            "relative_residual_p84",
            "wavefronts",
        ],
    )
    loop_cols = [
        "beta",
        "r0_cm",
        "v_ms",
        "photons",
        "reconstructor",
        "alpha",
        "strehl_mean_pct",
        "strehl_std_pct",
        "residual_rms_rad",
        "clipped_per_run",
        "runs",
        "iterations",
        "per_run_pct",
    ]
    _write_csv(csvd / "table2.csv", t2, loop_cols)
    _write_csv(
        csvd / "outer_scale.csv",
        outer,
        [
            "beta",
            "r0_cm",
            "v_ms",
            "outer_scale_m",
            "alpha",
            "strehl_mean_pct",
            "strehl_std_pct",
            "runs",
            "iterations",
            "per_run_pct",
        ],
    )
    _write_csv(
        csvd / "fitting.csv",
        fitting,
        [
            "beta",
            "r0_cm",
            "reconstructor",
            "screens",
            "fitting_phase_rms_rad",
            "response_rms_rad",
            "response_std_rad",
            "response_max_rad",
        ],
    )
    _write_csv(csvd / "fig7.csv", f7_all, loop_cols)
    _write_csv(
        csvd / "alpha_scan.csv",
        scan["rows"],
        [
            "beta",
            "r0_cm",
            "v_ms",
            "photons",
            "alpha_factor",
            "alpha",
            "paper_alpha",
            "strehl_mean_pct",
            "strehl_std_pct",
        ],
    )
    _write_csv(
        csvd / "training.csv",
        list(train.values()),
        [
            "beta",
            "mode",
            "epochs",
            "best_epoch",
            "best_val_J",
            "baseline_J",
            "baseline_label",
            "seconds",
            "threads",
            "device",
            "precision",
            "samples_per_s",
            "val_J",
        ],
    )
    timings = [
        {
            "stage": k,
            "seconds": (v or {}).get("elapsed_s"),
            "resumed": (v or {}).get("resumed"),
            "finished": (v or {}).get("finished"),
            "loadavg_1min": (v or {}).get("loadavg_1min"),
        }
        for k, v in stamps.items()
        if k != "report"
    ]
    _write_csv(
        csvd / "timings.csv",
        timings,
        ["stage", "seconds", "resumed", "finished", "loadavg_1min"],
    )
    paper_rows = [
        {
            "beta": b,
            "r0_cm": k[0],
            "v_ms": k[1],
            "reconstructor": rec,
            "strehl_mean_pct": m,
            "strehl_std_pct": s,
        }
        for b, d in PAPER_TABLE2.items()
        for k, recs in d.items()
        for rec, (m, s) in recs.items()
    ]
    _write_csv(
        csvd / "paper_table2.csv",
        paper_rows,
        ["beta", "r0_cm", "v_ms", "reconstructor", "strehl_mean_pct", "strehl_std_pct"],
    )

    # Figures
    figd = out / "figures"
    figs: list[tuple[str, str]] = []
    if train:
        _training_plot(train, figd / "training.png")
        figs.append(("training.png", "validation J per epoch (dashed: MVM alone / zero output)"))
    if fig5:
        _fig5_plot(fig5, figd / "fig5.png")
        figs.append(("fig5.png", "Fig. 5: relative residual RMS vs input RMS (16-84 % band)"))
    if scan["rows"]:
        _alpha_plot(scan["rows"], figd / "alpha_scan.png")
        figs.append(("alpha_scan.png", "closed-loop Strehl vs MVM alpha (scan seeds)"))
    for b in sorted({r["beta"] for r in t2}, key=_beta_value):
        name = f"table2_{beta_tag(_beta_value(b))}.png"
        _table2_plot(out, t2, b, figd / name, cfg.loop_hz)
        figs.append((name, f"Table 2 / Fig. 6, beta {b}: Strehl vs time, mean and 16-84 % band"))
    if f7_all:
        _fig7_plot(f7_all, figd / "fig7.png")
        figs.append(
            ("fig7.png", f"Fig. 7: Strehl vs photons per frame (beta {beta_label(plan.fig7_beta)})")
        )

    results = {
        "preset": plan.preset,
        "plan": plan.to_dict(),
        "config": cfg.to_dict(),
        "config_hash": cfg.hash(),
        "machine": machine,
        "timings": timings,
        "mvm": mvms,
        "training": train,
        "fig5": fig5,
        "fitting": fitting,
        "fitting_check": fit_check,
        "outer_scale": outer,
        "alpha_scan": scan,
        "table2": t2,
        "fig7": f7_all,
        "paper_table2": paper_rows,
        "findings": findings,
        "backends": backends,
    }
    atomic_write_json(out / "results.json", results)
    md = _markdown(
        plan,
        cfg,
        machine,
        timings,
        mvms,
        train,
        fig5,
        scan,
        t2,
        f7_all,
        findings,
        figs,
        backends,
        fitting,
        fit_check,
        outer,
    )
    atomic_write_bytes(out / "report.md", md.encode())
    return {
        "findings": {
            "pass": findings["pass"],
            "claims": [
                {"id": c["id"], "claim": c["claim"], "pass": c["pass"]} for c in findings["claims"]
            ],
        },
        "fitting": {"pass": fit_check["pass"], "worst_ratio": fit_check["worst_ratio"]},
        "figures": [f for f, _ in figs],
    }


def _markdown(
    plan: Plan,
    cfg: Any,
    machine: dict[str, Any],
    timings: list[dict[str, Any]],
    mvms: dict[str, Any],
    train: dict[str, Any],
    fig5: list[dict[str, Any]],
    scan: dict[str, Any],
    t2: list[dict[str, Any]],
    f7: list[dict[str, Any]],
    findings: dict[str, Any],
    figs: list[tuple[str, str]],
    backends: list[str],
    fitting: list[dict[str, Any]] | None = None,
    fit_check: dict[str, Any] | None = None,
    outer: list[dict[str, Any]] | None = None,
) -> str:
    L: list[str] = []
    add = L.append
    add(f"# nlwfs reproduce: Landman & Haffert 2020, preset `{plan.preset}`\n")
    add(f"Plan: {plan.description}.\n")
    changed = _plan_changes(plan)
    if changed:
        add(
            "**This run changed the preset's plan** (so it is not the preset's full run): "
            + "; ".join(f"`{k}` = `{json.dumps(v, default=str)}`" for k, v in changed.items())
            + ".\n"
        )
    verdict = "PASS" if findings.get("pass") else "FAIL"
    add(f"**Findings: {verdict}** (details in [Findings](#findings)).\n")
    if fit_check and fit_check.get("rows"):
        fv = "PASS" if fit_check["pass"] else "FAIL"
        add(
            f"**Fitting-error test: {fv}**: every model's response to turbulence the DM cannot "
            f"fit is at most {FITTING_MAX_RATIO:g}x the MVM's (worst "
            f"{fit_check['worst_ratio']:.2f}x; see [the test](#fitting-error-test-loop-safety)).\n"
        )
    if "numpy" in backends:
        add(
            "> Note: the CNN ran on the numpy fallback (`nlwfs.Reconstructor` was not available); "
            "numbers are the same network, only slower.\n"
        )

    add("## System and machine\n")
    add("| item | value |\n|---|---|")
    add(
        f"| config | `{cfg.name}` hash `{cfg.hash()}`: D = {cfg.diameter_m:g} m, lambda = "
        f"{cfg.wavelength_m * 1e6:g} um, pupil {cfg.pupil_pixels} px, images "
        f"{cfg.output_pixels} px, {cfg.actuators_across} actuators across, hw = "
        f"{cfg.filter_halfwidth_lod:g} lambda/D, {cfg.photons:.0e} photons, loop "
        f"{cfg.loop_hz:g} Hz, gain {cfg.gain:g}, leak {cfg.leakage:g} |"
    )
    if plan.config_overrides:
        add(f"| overrides | `{json.dumps(plan.config_overrides)}` |")
    ho = plan.dataset_highorder
    ho_s = "none (DM shapes only, as the paper)" if ho is None else json.dumps(ho)
    add(
        f"| dataset | {plan.samples} samples per beta (80/20), sigma log-uniform "
        f"{plan.rms_range[0]:g}-{plan.rms_range[1]:g} rad; turbulence beyond the DM: {ho_s} |"
    )
    ran = sorted(
        {f"{v.get('precision')} on {v.get('device')}" for v in train.values() if v.get("precision")}
    )
    ran_s = ", ".join(ran) if ran else f"precision {plan.precision}"
    add(
        f"| training | {plan.epochs} epochs, lr 1e-3 x0.5 every {plan.lr_step}, batch "
        f"{plan.batch_size}, eps {plan.eps:g}, {ran_s} |"
    )
    precs = sorted({str(r["mvm_precision"]) for r in t2 if r.get("mvm_precision")})
    prec_s = f"; MVM applied in {', '.join(precs)}" if precs else ""
    if precs == ["int16-factored"]:
        prec_s += " (compared with fp32 run by run in `benchmarks/loop_precision.py`)"
    add(
        f"| closed loop | {plan.runs} runs x {plan.iterations} iterations, statistic over the "
        f"last {plan.last}; seed {plan.loop_seed} (alpha scan: {plan.scan_runs} runs, seed "
        f"{plan.scan_seed}){prec_s} |"
    )
    add(
        f"| machine | {machine['cpu']}, {machine['cores']} cores, {machine['memory_gib']} GiB; "
        f"{machine['os']}; Python {machine['python']}; nlwfs {machine['nlwfs']} |"
    )
    add(f"| CNN backend | {', '.join(backends) or '-'} |\n")

    add("## Timings\n")
    add(
        f"Wall-clock per stage on this machine ({machine['cores']} cores; the 1-minute load "
        "average at the end of the stage shows how much it was shared).\n"
    )
    add("| stage | time | load average | note |\n|---|---|---|---|")
    total = 0.0
    for t in timings:
        s = t.get("seconds")
        total += s or 0.0
        la = t.get("loadavg_1min")
        add(
            f"| {t['stage']} | {_fmt_s(s) if s is not None else '-'} | "
            f"{'-' if la is None else la} | {'resumed' if t.get('resumed') else ''} |"
        )
    add(f"| **total** (without report) | {_fmt_s(total)} | | |")
    add(f"\nExpected on an unshared 2-core machine: {_fmt_s(sum(plan.estimate_s(2).values()))}.\n")

    add("## MVM: interaction matrix and alpha (paper rule)\n")
    add(
        "The paper's rule: 20 alphas log-spaced over 1e-5..1e5, the lowest mean squared "
        "coefficient error on validation shapes with RMS < 0.3 rad (all RMS up to 5 rad for "
        "beta = 0), at the flux used.\n"
    )
    add("| beta | photons | alpha |\n|---|---|---|")
    for _k, m in mvms.items():
        add(f"| {m['beta']} | {m['photons']:.0e} | {m['alpha']:.4g} |")
    add("")

    if train:
        add("## Training\n")
        add("| beta | mode | epochs | best epoch | best val J | baseline J | time |")
        add("|---|---|---|---|---|---|---|")
        for _k, t in sorted(train.items()):
            add(
                f"| {t['beta']} | {t['mode']} | {t['epochs']} | {t['best_epoch']} | "
                f"{t['best_val_J']:.4f} | {t['baseline_J']:.4f} ({t['baseline_label']}) | "
                f"{_fmt_s(t['seconds'])} |"
            )
        add("")

    if fig5:
        add("## Fig. 5: relative residual RMS after one reconstruction\n")
        add(
            f"{plan.fig5_wavefronts} wavefronts per input RMS (coefficients N(0, sigma^2) per "
            f"actuator), {cfg.photons:.0e} photons; relative residual = phase RMS of "
            "phi(c - c_hat) / phase RMS of phi(c) over the pupil, mean over wavefronts. The "
            "paper gives Fig. 5 only as a plot (no table to compare with).\n"
        )
        levels = sorted({r["rms_rad"] for r in fig5})
        for b in sorted({r["beta"] for r in fig5}, key=_beta_value):
            add(f"beta = {b}\n")
            add("| input RMS (rad) | " + " | ".join(f"{x:g}" for x in levels) + " |")
            add("|---|" + "---|" * len(levels))
            for rec in (MVM, CNN, CNN_MVM):
                vals = {
                    r["rms_rad"]: r["relative_residual_mean"]
                    for r in fig5
                    if r["beta"] == b and r["reconstructor"] == rec
                }
                add(
                    f"| {rec} | "
                    + " | ".join(f"{vals[x]:.3f}" if x in vals else "-" for x in levels)
                    + " |"
                )
            add("")

    if fitting:
        _fitting_section(add, fitting, fit_check or check_fitting(fitting), plan)

    if t2:
        add("## Table 2: closed-loop Strehl (%)\n")
        add(
            f"Mean +- std over {plan.runs} runs of each run's mean Strehl over the last "
            f"{plan.last} of {plan.iterations} iterations (paper: 20 runs x 1000 iterations), "
            f"at the sensing wavelength ({cfg.wavelength_m * 1e6:g} um), r0 given at 550 nm. "
            "MVM and CNN+MVM use the paper-rule alpha (column alpha); the tuned MVM uses the "
            "alpha with the best closed-loop Strehl of a scan on separate seeds (its own "
            "column). Paper values in brackets.\n"
        )
        ix = _index(t2)
        for b in sorted({r["beta"] for r in t2}, key=_beta_value):
            paper = PAPER_TABLE2.get(b, {})
            a0 = next(
                (r["alpha"] for r in t2 if r["beta"] == b and r["reconstructor"] == MVM), None
            )
            add(f"beta = {b} (paper-rule alpha {_alpha_s(a0)})\n")
            add(
                "| r0 (cm) | v (m/s) | MVM [paper] | CNN [paper] | CNN+MVM [paper] | "
                "tuned MVM | tuned alpha | CNN+MVM - MVM | CNN+MVM - tuned |"
            )
            add("|---|---|---|---|---|---|---|---|---|")
            for _b, r0, v in [c for c in _conds(t2) if c[0] == b]:
                g = {rec: ix.get((b, r0, v, rec)) for rec in RECS}
                pp = paper.get((r0, v)) or paper.get((round(r0, 1), v)) or {}

                def cell(rec: str, g: dict = g, pp: dict = pp) -> str:
                    r = g.get(rec)
                    ours = _pm(r["strehl_mean_pct"], r["strehl_std_pct"]) if r else "-"
                    ref = pp.get(rec)
                    return f"{ours} [{_pm(*ref)}]" if ref else ours

                tu = g.get(MVM_TUNED)
                d1 = d2 = "-"
                if g.get(CNN_MVM) and g.get(MVM):
                    d1 = f"{g[CNN_MVM]['strehl_mean_pct'] - g[MVM]['strehl_mean_pct']:+.1f}"
                if g.get(CNN_MVM) and tu:
                    d2 = f"{g[CNN_MVM]['strehl_mean_pct'] - tu['strehl_mean_pct']:+.1f}"
                add(
                    f"| {r0:g} | {v:g} | {cell(MVM)} | {cell(CNN)} | {cell(CNN_MVM)} | "
                    f"{_pm(tu['strehl_mean_pct'], tu['strehl_std_pct']) if tu else '-'} | "
                    f"{_alpha_s(tu['alpha']) if tu else '-'} | {d1} | {d2} |"
                )
            add("")

    if outer and t2:
        _outer_scale_section(add, outer, t2, cfg)

    if f7:
        add(f"## Fig. 7: Strehl (%) vs photon flux, beta = {beta_label(plan.fig7_beta)}\n")
        add(
            "MVM: alpha by the paper's rule at each flux; tuned MVM: best closed-loop alpha at "
            "each flux; CNN+MVM: the network trained at "
            f"{cfg.photons:.0e} photons on top of its own MVM (alpha in brackets). Points at "
            f"{cfg.photons:.0e} photons are the Table 2 runs. The paper gives Fig. 7 only as "
            "a plot.\n"
        )
        conds = sorted({(float(r["r0_cm"]), float(r["v_ms"])) for r in f7}, reverse=True)
        phs = sorted({float(r["photons"]) for r in f7})
        for r0, v in conds:
            add(f"r0 = {r0:g} cm, v = {v:g} m/s\n")
            add("| photons | " + " | ".join(f"{p:.0e}" for p in phs) + " |")
            add("|---|" + "---|" * len(phs))
            for rec in (MVM, MVM_TUNED, CNN_MVM):
                cells = []
                for p in phs:
                    r = next(
                        (
                            x
                            for x in f7
                            if float(x["r0_cm"]) == r0
                            and float(x["v_ms"]) == v
                            and x["reconstructor"] == rec
                            and math.isclose(float(x["photons"]), p)
                        ),
                        None,
                    )
                    cells.append(
                        "-"
                        if r is None
                        else f"{_pm(r['strehl_mean_pct'], r['strehl_std_pct'])} "
                        f"({_alpha_s(r['alpha'])})"
                    )
                add(f"| {rec} | " + " | ".join(cells) + " |")
            add("")

    if scan.get("best"):
        add("## Closed-loop alpha scan (tuned MVM)\n")
        add(
            f"Alpha = factor x paper-rule alpha, factors {list(plan.alpha_factors)}; "
            f"{plan.scan_runs} runs per point on seed {plan.scan_seed} (not the reported runs' "
            "seed). Best per condition:\n"
        )
        add(
            "| beta | r0 (cm) | v (m/s) | photons | paper alpha | best alpha | factor | Strehl "
            "at best (%) | Strehl at paper alpha (%) |"
        )
        add("|---|---|---|---|---|---|---|---|---|")
        at1 = {r["condition"]: r for r in scan["rows"] if math.isclose(r["alpha_factor"], 1.0)}
        for key, b in sorted(
            scan["best"].items(),
            key=lambda kv: (
                _beta_value(kv[1]["beta"]),
                kv[1]["photons"],
                -kv[1]["r0_cm"],
                kv[1]["v_ms"],
            ),
        ):
            p1 = at1.get(key)
            add(
                f"| {b['beta']} | {b['r0_cm']:g} | {b['v_ms']:g} | {b['photons']:.0e} | "
                f"{b['paper_alpha']:.3g} | {b['alpha']:.3g} | {b['alpha_factor']:g} | "
                f"{b['strehl_mean_pct']:.1f} | "
                f"{'-' if p1 is None else format(p1['strehl_mean_pct'], '.1f')} |"
            )
        edge = [
            b
            for b in scan["best"].values()
            if b["alpha_factor"] in (min(plan.alpha_factors), max(plan.alpha_factors))
        ]
        if edge:
            add(
                f"\n{len(edge)} condition(s) have their best alpha at the edge of the grid: the "
                "true optimum may lie outside it."
            )
        add("")

    add("## Findings\n")
    add(
        "Criteria: 'within the spread' = mean(CNN+MVM) >= mean(MVM) - max of the two run-to-run "
        "stds; 'clearly higher' = gain > max of the two stds; the paired standard error of the "
        "difference (same atmospheres for every reconstructor) is given for reference.\n"
    )
    for c in findings.get("claims", []):
        add(f"- **{_verdict_s(c['pass'])}**: {c['claim']}")
        bad = [d for d in c["details"] if not d["pass"]]
        shown = bad if bad else c["details"][:0]
        for d in shown:
            add(
                f"    - beta {d['beta']}, r0 {d['r0_cm']:g} cm, v {d['v_ms']:g} m/s: {d['a']} "
                f"{d['a_pct']:.1f} +- {d['a_std']:.1f} vs {d['b']} {d['b_pct']:.1f} +- "
                f"{d['b_std']:.1f} (diff {d['diff_pct']:+.1f}, paired s.e. "
                f"{d['paired_se_pct']:.1f})"
            )
        if c["details"] and not bad:
            diffs = [d["diff_pct"] for d in c["details"]]
            add(
                f"    - all {len(diffs)} conditions hold; differences "
                f"{min(diffs):+.1f} to {max(diffs):+.1f} points"
            )
    add("")
    add("### Closing note\n")
    add(_closing_note(findings, plan))
    add("")

    if figs:
        add("## Figures\n")
        for f, cap in figs:
            add(f"![{cap}](figures/{f})\n")
            add(f"*{cap}*\n")
    add("## Files\n")
    add(
        "`results.json` (every number), `csv/` (fig5, table2, fig7, alpha_scan, training, "
        "timings, paper_table2), `figures/`, per-task closed-loop series in "
        "`table2/tasks/*.npz`, `fig7/tasks/*.npz`, `alpha_scan/tasks/*.npz`; stage stamps in "
        "`stages/`.\n"
    )
    return "\n".join(L) + "\n"


def _closing_note(findings: dict[str, Any], plan: Plan) -> str:
    claims = findings.get("claims", [])
    if not claims:
        return "No Table 2 results: the findings could not be checked."
    main = [c for c in claims if "tuned" not in c["id"] and c["pass"] is not None]
    failed = [c for c in main if not c["pass"]]
    tuned_failed = [c for c in claims if "tuned" in c["id"] and c["pass"] is False]
    parts = []
    if not failed:
        n = "three" if len(main) == 3 else f"{len(main)} checked"
        parts.append(
            f"The {n} findings of the paper hold at this scale against the paper-rule MVM."
        )
    else:
        parts.append(
            f"{len(failed)} of the paper's {len(main)} findings do NOT hold at this scale: "
            + "; ".join(
                f"'{c['claim']}' fails in "
                + ", ".join(
                    f"beta {d['beta']} r0 {d['r0_cm']:g} v {d['v_ms']:g} "
                    f"({d['a_pct']:.1f} vs {d['b_pct']:.1f})"
                    for d in c["details"]
                    if not d["pass"]
                )
                for c in failed
            )
            + "."
        )
    if tuned_failed:
        parts.append(
            "Against the best-tuned MVM: "
            + "; ".join(
                f"'{c['claim']}' fails in {sum(not d['pass'] for d in c['details'])} of "
                f"{len(c['details'])} conditions"
                for c in tuned_failed
            )
            + "."
        )
    else:
        parts.append("They also hold against the best-tuned MVM.")
    if plan.preset != "paper":
        parts.append(
            f"This is the `{plan.preset}` preset (fewer actuators, pixels, samples, epochs, "
            "runs and iterations than the paper): absolute Strehls are lower than the paper's "
            "because of the larger DM fitting error, and the CNN is less trained."
        )
    return " ".join(parts)
