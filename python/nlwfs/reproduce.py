"""``nlwfs reproduce``: the experiments of Landman & Haffert 2020 (section 3) in one command.

The chain, as a graph of cached stages (outputs under ``--out``, default ``runs/<preset>``)::

    dataset ----+--> train --+--> fig5 ------------+
    mvm --------+            +--> table2 --+       +--> report
      |                      +--> fig7 ----+-------+
      +--> alpha_scan -----------^---------^

(``train``, ``fig5``, ``table2`` and ``fig7`` also read the MVMs; ``report`` reads everything.)

- ``dataset``: one training set per beta (random DM shapes, sigma log-uniform 0.003-5 rad,
  80/20 split; :mod:`nlwfs.dataset`, resumable).
- ``mvm``: interaction matrix and Tikhonov alpha by the paper's rule (validation-MSE sweep,
  :meth:`nlwfs.Mvm.calibrate`) per beta, and for the Fig. 7 beta at every photon flux.
- ``train``: the CNN and the CNN+MVM for every beta (``python -m nlwfs_train`` in
  subprocesses, so that this package never imports torch; resumable from its checkpoints).
- ``fig5``: relative residual phase RMS after one reconstruction vs input RMS (paper Fig. 5).
- ``alpha_scan``: closed-loop Strehl of the MVM over an alpha grid, per Table 2 / Fig. 7
  condition, on seeds separate from the reported runs (the best-tuned MVM of the project rule).
- ``table2``: closed-loop Strehl (mean and std over runs of each run's mean Strehl over the last
  100 iterations) for MVM (paper alpha), MVM (tuned alpha), CNN and CNN+MVM (paper Table 2).
- ``fig7``: the same for a sweep of photon fluxes at two conditions, beta = 1/3 (paper Fig. 7).
- ``report``: ``report.md``, PNG figures, CSV and JSON of every number (:mod:`nlwfs.report`).

Caching: each stage writes ``stages/<stage>.stamp.json`` atomically, last, holding the hash of its
inputs (config hashes, the plan entries it uses, the run ids of its upstream stages, the stage
version). A stage whose stamp matches is skipped; ``force`` redoes it, which gives it a new run id
and so invalidates everything downstream. An interrupted stage resumes: datasets and training
resume natively, and every closed-loop task writes its own result file, so finished tasks are not
redone.

Scale-out: closed-loop work is a list of plain dict tasks mapped by :func:`loop_task` (picklable,
idempotent, reads and writes only the paths in the task). Locally they run on a process pool
over the cores; a distributed engine can map the same function, e.g. with Ray
``ray.get([ray.remote(loop_task).remote(t) for t in tasks])`` or with Dask
``dask.bag.from_sequence(tasks).map(loop_task).compute()`` (the output folder must then be on a
shared file system). :func:`table2_tasks` / :func:`fig7_tasks` / :func:`alpha_scan_tasks` build
the lists.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import dataclasses
import datetime as _dt
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._io import atomic_write_json, atomic_write_with, json_default
from .config import Config

__all__ = [
    "PAPER_TABLE2",
    "PLANS",
    "STAGES",
    "Plan",
    "RunResult",
    "add_cli",
    "alpha_scan_tasks",
    "describe_plan",
    "fig5_task",
    "fig7_tasks",
    "load_reconstructor",
    "loop_task",
    "plan_for",
    "run",
    "run_tasks",
    "table2_tasks",
]

STAGE_FORMAT = "nlwfs.reproduce.stage/1"

# Landman & Haffert 2020, Table 2: Strehl (%) mean +- std over 20 runs of the mean over the last
# 100 iterations; beta -> (r0 cm, v m/s) -> reconstructor -> (mean, std).
PAPER_TABLE2: dict[str, dict[tuple[float, float], dict[str, tuple[float, float]]]] = {
    "1/3": {
        (20, 0): {"MVM": (86.2, 0.5), "CNN": (75.8, 2.9), "CNN+MVM": (86.6, 0.4)},
        (20, 5): {"MVM": (83.8, 0.6), "CNN": (72.2, 1.1), "CNN+MVM": (83.9, 0.7)},
        (20, 10): {"MVM": (79.6, 0.9), "CNN": (68.9, 2.8), "CNN+MVM": (80.8, 0.6)},
        (10, 0): {"MVM": (60.4, 1.3), "CNN": (29.5, 9.0), "CNN+MVM": (61.9, 1.4)},
        (10, 5): {"MVM": (52.0, 1.8), "CNN": (27.4, 5.7), "CNN+MVM": (55.5, 1.2)},
        (10, 10): {"MVM": (35.0, 3.4), "CNN": (15.8, 4.6), "CNN+MVM": (47.6, 1.3)},
        (6.7, 0): {"MVM": (33.2, 2.7), "CNN": (3.3, 0.6), "CNN+MVM": (37.3, 1.9)},
        (6.7, 5): {"MVM": (12.1, 4.7), "CNN": (1.4, 0.3), "CNN+MVM": (23.9, 5.0)},
        (6.7, 10): {"MVM": (2.1, 0.5), "CNN": (0.7, 0.1), "CNN+MVM": (10.9, 2.6)},
    },
    "1": {
        (20, 0): {"MVM": (88.3, 0.5), "CNN": (58.8, 1.6), "CNN+MVM": (88.0, 0.5)},
        (20, 5): {"MVM": (83.9, 0.9), "CNN": (58.7, 1.2), "CNN+MVM": (84.3, 1.1)},
        (20, 10): {"MVM": (79.1, 1.2), "CNN": (60.8, 1.1), "CNN+MVM": (81.9, 0.8)},
        (10, 0): {"MVM": (62.8, 2.0), "CNN": (49.6, 2.0), "CNN+MVM": (62.7, 1.3)},
        (10, 5): {"MVM": (33.9, 8.4), "CNN": (48.2, 2.6), "CNN+MVM": (53.9, 2.1)},
        (10, 10): {"MVM": (5.3, 2.6), "CNN": (43.1, 5.2), "CNN+MVM": (48.2, 3.2)},
        (6.7, 0): {"MVM": (15.1, 9.0), "CNN": (3.8, 1.5), "CNN+MVM": (22.3, 7.6)},
        (6.7, 5): {"MVM": (2.2, 0.6), "CNN": (3.9, 0.9), "CNN+MVM": (11.7, 5.1)},
        (6.7, 10): {"MVM": (0.8, 0.1), "CNN": (3.0, 0.8), "CNN+MVM": (4.5, 1.2)},
    },
}

#: Reconstructor labels used in every table (the tuned MVM carries its alpha separately).
MVM, MVM_TUNED, CNN, CNN_MVM = "MVM", "MVM (tuned alpha)", "CNN", "CNN+MVM"


# =============================================================================================
# The plan: everything a preset's run does, in one place
# =============================================================================================
@dataclass(frozen=True)
class Plan:
    """What ``nlwfs reproduce`` does for one preset. ``preset`` and ``config_overrides`` give the
    system (``Config.preset(preset, **config_overrides)``); the rest sizes each stage. Derive
    variants with :meth:`replace`."""

    preset: str
    description: str = ""
    config_overrides: dict[str, Any] = field(default_factory=dict)
    # Stage dataset: samples per beta (80 % train, 20 % validation), sigma range (rad).
    samples: int = 80_000
    dataset_seed: int = 0
    rms_range: tuple[float, float] = (0.003, 5.0)
    #: Turbulence beyond the DM's reach in a fraction of the training samples
    #: (``nlwfs.dataset.generate(highorder=...)``, e.g. ``{"fraction": 0.25, "r0_range_m":
    #: [0.1, 0.4]}``); None, the paper's choice, trains on DM shapes only.
    dataset_highorder: dict[str, Any] | None = None
    # Stage mvm: the paper's alpha rule.
    mvm_seed: int = 1
    mvm_n_val: int = 1000
    # Stage train (nlwfs_train): epochs, lr halved every lr_step epochs, batch, loss eps.
    epochs: int = 100
    lr_step: int = 20
    batch_size: int = 64
    eps: float = 0.01
    #: nlwfs_train ``--precision``: auto = bf16 on CUDA and on CPUs with bf16 units, else fp32.
    precision: str = "auto"
    #: nlwfs_train ``--device``: auto = the CUDA GPUs when torch sees any (one model per GPU at
    #: a time), else the CPU (one model per core). A runtime choice, not part of the cache key.
    device: str = "auto"
    train_seed: int = 0
    #: Which models to train per beta (a subset of ``("cnn", "cnn+mvm")``); the stages after
    #: training evaluate only these.
    modes: tuple[str, ...] = ("cnn", "cnn+mvm")
    #: A folder of shipped models (``nlwfs.shipped``: ``manifest.json`` + exports): the models it
    #: holds for this run's configs and MVMs are used instead of trained (``--models DIR``).
    models: str | None = None
    # Stage fig5.
    fig5_betas: tuple[float, ...] = (0.0, 1 / 3, 1.0)
    fig5_rms: tuple[float, ...] = (0.01, 0.02, 0.05, 0.1, 0.2, 0.4, 0.7, 1.0, 1.5, 2.0, 3.0)
    fig5_wavefronts: int = 50
    fig5_seed: int = 5
    # Stage fitting: the DM-space response to pure fitting error (nlwfs.fitting), per model.
    fitting_r0_cm: tuple[float, ...] = (40.0, 20.0, 10.0)
    fitting_screens: int = 16
    fitting_seed: int = 7
    # Stages alpha_scan / table2 / fig7: closed loop.
    table2_betas: tuple[float, ...] = (1 / 3, 1.0)
    r0_cm: tuple[float, ...] = (20.0, 10.0, 6.7)
    wind_ms: tuple[float, ...] = (0.0, 5.0, 10.0)
    runs: int = 20
    iterations: int = 1000
    last: int = 100
    loop_seed: int = 0
    #: Stage outer_scale: the MVM rows of Table 2 at these r0 again with this outer scale (m;
    #: the paper used hcipy's defaults, the presets L0 = 40 m); None skips the check.
    outer_scale_check_m: float | None = 1e4
    outer_scale_r0_cm: tuple[float, ...] = (20.0, 10.0)
    # The tuned MVM: alpha = factor x (paper-rule alpha), scanned in closed loop.
    alpha_factors: tuple[float, ...] = (1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0)
    scan_runs: int = 5
    scan_seed: int = 1_000_003
    # Fig. 7: beta, (r0 cm, v m/s) conditions, photon fluxes per frame.
    fig7_beta: float = 1 / 3
    fig7_conditions: tuple[tuple[float, float], ...] = ((20.0, 5.0), (10.0, 10.0))
    fig7_photons: tuple[float, ...] = (1e3, 1e4, 1e5, 1e6, 1e7)
    #: Measured cost constants on the reference machine (see :meth:`estimate_s`).
    costs: dict[str, float] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        modes = tuple(self.modes)
        if not modes or len(set(modes)) != len(modes) or not set(modes) <= {"cnn", "cnn+mvm"}:
            raise ValueError(f"plan modes must be distinct entries of cnn, cnn+mvm, got {modes}")
        object.__setattr__(self, "modes", tuple(m for m in ("cnn", "cnn+mvm") if m in modes))

    def replace(self, **changes: Any) -> Plan:
        """A copy with some entries changed."""
        return dataclasses.replace(self, **changes)

    def with_setting(self, item: str) -> Plan:
        """A copy with one ``FIELD=VALUE`` entry changed (VALUE as JSON, else a string; JSON
        lists become tuples where the field holds a tuple); ``ValueError`` names an unknown
        field, a value of the wrong type, or a field that is not a plan setting."""
        if "=" not in item:
            raise ValueError(f"--plan expects FIELD=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        k = k.strip()
        fields = {f.name: f for f in dataclasses.fields(self)}
        if k not in fields or k in ("preset", "costs", "config_overrides"):
            settable = sorted(set(fields) - {"preset", "costs", "config_overrides"})
            raise ValueError(f"--plan: no plan field {k!r}; one of {', '.join(settable)}")
        try:
            val: Any = json.loads(v)
        except json.JSONDecodeError:
            val = v
        old = getattr(self, k)
        if isinstance(old, tuple) and isinstance(val, list):
            val = tuple(tuple(x) if isinstance(x, list) else x for x in val)
        ok = (
            val is None
            if old is None
            else isinstance(val, type(old))
            or (isinstance(old, float) and isinstance(val, int) and not isinstance(val, bool))
        )
        if old is None and isinstance(val, dict):
            ok = True
        if val is None and "None" in str(fields[k].type):
            ok = True  # an optional setting switched off
        if not ok:
            words = {"int": "an integer", "float": "a number", "str": "a string", "bool": "a bool"}
            want = words.get(type(old).__name__, f"a {type(old).__name__}")
            raise ValueError(f"--plan {k}: expected {want} like {old!r}, got {val!r}")
        if isinstance(old, float) and isinstance(val, int):
            val = float(val)
        return self.replace(**{k: val})

    # -- derived ---------------------------------------------------------------------------
    def base_config(self) -> Config:
        return Config.preset(self.preset, **self.config_overrides)

    @property
    def betas(self) -> tuple[float, ...]:
        """Every beta any stage needs (datasets, MVMs and models are made for these)."""
        return tuple(sorted({*self.fig5_betas, *self.table2_betas, self.fig7_beta}))

    def config(self, beta: float) -> Config:
        return self.base_config().replace(beta=float(beta))

    def conditions(self) -> list[tuple[float, float, float]]:
        """Table 2 conditions (beta, r0 cm, v m/s)."""
        return [(b, r, v) for b in self.table2_betas for r in self.r0_cm for v in self.wind_ms]

    def outer_scale_conditions(self) -> list[tuple[float, float, float]]:
        """The Table 2 conditions (beta, r0 cm, v m/s) whose MVM row is rerun with the outer
        scale ``outer_scale_check_m`` (none when it is None)."""
        if self.outer_scale_check_m is None:
            return []
        return [c for c in self.conditions() if c[1] in self.outer_scale_r0_cm]

    def fig7_fluxes(self) -> list[float]:
        """Fig. 7 fluxes that need their own runs (the configured flux comes from Table 2
        when its conditions are there)."""
        ph = self.base_config().photons
        in_t2 = self.fig7_beta in self.table2_betas and all(
            r in self.r0_cm and v in self.wind_ms for r, v in self.fig7_conditions
        )
        return [p for p in self.fig7_photons if not (in_t2 and math.isclose(p, ph))]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("costs")
        return d

    # -- run time -------------------------------------------------------------------------
    def estimate_s(self, cores: int = 2) -> dict[str, float]:
        """Expected seconds per stage on ``cores`` cores of the reference machine, from the
        measured cost constants in ``costs``: ``dataset_ms`` (per sample, one core), ``step_ms``
        and ``val_ms`` (training step of 64 / validation batch of 256, one thread per model,
        models trained ``cores`` at a time), ``mvm_ms`` / ``cnn_ms`` (one closed-loop
        iteration with that reconstructor on one core)."""
        c = self.costs
        nb = len(self.betas)
        n_val = round(0.2 * self.samples)
        n_train = self.samples - n_val
        models = len(self.modes) * nb
        rounds = math.ceil(models / cores)
        epoch = (n_train / self.batch_size) * c.get("step_ms", 0) + (n_val / 256) * c.get(
            "val_ms", 0
        )
        mvm_ms, cnn_ms = c.get("mvm_ms", 0.0), c.get("cnn_ms", 0.0)
        it = self.iterations
        n_cond = len(self.conditions())
        n_f7 = len(self.fig7_fluxes()) * len(self.fig7_conditions)
        scan = (n_cond + n_f7) * len(self.alpha_factors) * self.scan_runs * it * mvm_ms
        n_cnn = len(self.modes)  # CNN and/or CNN+MVM next to the MVM and the tuned MVM
        t2 = n_cond * self.runs * it * (2 * mvm_ms + n_cnn * cnn_ms)
        f7 = n_f7 * self.runs * it * (2 * mvm_ms + ("cnn+mvm" in self.modes) * cnn_ms)
        n_l0 = len(self.outer_scale_conditions())
        l0 = n_l0 * self.runs * it * mvm_ms
        fig5 = len(self.fig5_betas) * len(self.fig5_rms) * self.fig5_wavefronts
        return {
            "dataset": nb * self.samples * c.get("dataset_ms", 0) / 1e3 / cores,
            "mvm": (nb + len(self.fig7_photons)) * c.get("mvm_cal_s", 0),
            "train": rounds * self.epochs * epoch / 1e3 * c.get("train_contention", 1.0),
            "fig5": fig5 * 3 * c.get("fig5_ms", 0) / 1e3,
            "fitting": nb
            * (len(self.fitting_r0_cm) + 1)
            * self.fitting_screens
            * 3
            * c.get("fig5_ms", 0)
            / 1e3,
            "alpha_scan": scan / 1e3 / cores,
            "table2": t2 / 1e3 / cores,
            "fig7": f7 / 1e3 / cores,
            "outer_scale": l0 / 1e3 / cores,
            "report": 10.0,
        }


# Cost constants measured on the reference machine (2 shared cores of an AVX-512 Xeon with AMX,
# 24 GiB): dataset generation (quick 1355 samples/s on 2 cores), `python -m nlwfs_train.bench
# --threads 1` (quick bf16: 54 ms per step of 64, 178 ms per validation batch of 256; paper fp32:
# 660 / 970 ms), closed-loop time per iteration and core (MVM: quick 1.1 ms, paper 15 ms; CNN or
# CNN+MVM through nlwfs.Reconstructor: quick 1.8 ms; paper: estimated).
_QUICK_COSTS = {
    "dataset_ms": 1.5,
    "mvm_cal_s": 0.5,
    "step_ms": 54.0,
    "val_ms": 178.0,
    "train_contention": 1.15,
    "mvm_ms": 1.1,
    "cnn_ms": 1.8,
    "fig5_ms": 0.5,
}
# Paper size: training steps as above (AVX-512 Xeon, fp32, one thread); dataset, MVM
# calibration and the closed loops from the stage times of a paper-size run on a 2-core AMD
# EPYC Zen 3 VM, avx2 (nlwfs 0.5.2+, 2026-12-22, docs/paper-run/): 80,000 samples in 4 min,
# calibration 3 s, alpha scan 405,000 MVM iterations in 5 min (1.5 ms per iteration and core,
# int16-factored), Table 2 180,000 iterations each of MVM, tuned MVM and fp32 CNN+MVM in 10 min
# (so ~3.8 ms per CNN+MVM iteration and core).
_PAPER_COSTS = {
    "dataset_ms": 6.0,
    "mvm_cal_s": 3.0,
    "step_ms": 660.0,
    "val_ms": 970.0,
    "train_contention": 1.15,
    "mvm_ms": 1.5,
    "cnn_ms": 3.8,
    "fig5_ms": 3.0,
}

PLANS: dict[str, Plan] = {
    "paper": Plan(
        preset="paper",
        description="the paper's scale: 80,000 samples, 100 epochs (lr halved every 20), "
        "20 runs x 1000 iterations per condition, alpha scan over 9 factors x 5 runs",
        costs=_PAPER_COSTS,
    ),
    "quick": Plan(
        preset="quick",
        description="CPU-sized (<= 45 min from an empty 2-core machine): the paper's telescope, "
        "wavelength and seeing with 16 actuators across, 20,000 samples (a quarter with "
        "turbulence beyond the DM's reach, see README), 12 epochs (lr halved every 4), loss "
        "eps 0.1, precision auto (bf16 on a GPU and on CPUs with bf16 units, fp32 elsewhere), "
        "10 runs x 600 iterations, alpha scan over 6 factors x 3 runs",
        samples=20_000,
        # 16 actuators leave 3.2x the paper's fitting error; a CNN trained on DM shapes alone
        # misreads it and breaks the loop (README, "The quick preset").
        dataset_highorder={"fraction": 0.25, "r0_range_m": [0.1, 0.4]},
        epochs=12,
        lr_step=4,
        eps=0.1,
        # precision "auto": bf16 autocast only where the hardware has bf16 units (AMX,
        # AVX-512-BF16, CUDA; the step cost above was measured in bf16 on AMX); elsewhere
        # PyTorch emulates it: 785 against 98 ms per step in fp32 on an AMD EPYC Zen 3, avx2
        # (`python -m nlwfs_train.bench --preset quick --threads 2 --batches 10`, 2026-12-22).
        runs=10,
        iterations=600,
        alpha_factors=(1e-4, 1e-3, 1e-2, 0.1, 1.0, 10.0),
        scan_runs=3,
        fig7_photons=(1e4, 1e5, 1e6, 1e7),
        costs=_QUICK_COSTS,
    ),
}


def plan_for(preset: str, **changes: Any) -> Plan:
    """The plan of a preset, with optional entries changed."""
    if preset not in PLANS:
        raise ValueError(f"no reproduce plan for preset {preset!r}; choose one of {sorted(PLANS)}")
    return PLANS[preset].replace(**changes) if changes else PLANS[preset]


def _fmt_s(s: float) -> str:
    s = max(0.0, float(s))
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.1f} h"


def describe_plan(preset: str) -> list[str]:
    """Lines describing a preset's reproduce plan and its expected run time."""
    p = plan_for(preset)
    est = p.estimate_s(cores=2)
    lines = [
        f"    reproduce: {p.description}",
        f"      dataset {p.samples} samples/beta for beta {_betas(p.betas)}; train {p.epochs} "
        f"epochs (lr x0.5 every {p.lr_step}), batch {p.batch_size}, eps {p.eps:g}"
        f", precision {p.precision}, device {p.device}; {len(p.betas) * len(p.modes)} models",
        f"      fig5 {len(p.fig5_rms)} RMS levels x {p.fig5_wavefronts} wavefronts; table2 "
        f"{len(p.conditions())} conditions x {p.runs} runs x {p.iterations} iterations (last "
        f"{p.last}); alpha scan {len(p.alpha_factors)} factors x {p.scan_runs} runs; fig7 "
        f"photons {', '.join(photons_tag(x) for x in p.fig7_photons)}",
        "      expected run time, 2 cores: "
        + ", ".join(f"{k} {_fmt_s(v)}" for k, v in est.items() if v >= 1)
        + f"; total {_fmt_s(sum(est.values()))}",
    ]
    if preset == "paper":
        gpu = _gpu_estimate(p)
        lines.append(f"      one GPU (estimate): {gpu}")
    return lines


def _gpu_estimate(p: Plan) -> str:
    """The paper preset on one GPU machine (16 cores): training on the GPU (estimated from the
    paper's ~2 h per model on a K80 for 100 epochs; a current datacentre GPU is ~15-30x a K80
    for this network) and the simulations on its 16 cores."""
    est = p.estimate_s(cores=16)
    cpu = sum(v for k, v in est.items() if k != "train")
    n = len(p.betas) * len(p.modes)
    train = n * 2 * 3600 / 20  # ~6 min per model
    return (
        f"~{_fmt_s(train + cpu)} (training ~{_fmt_s(train)} for {n} models with nlwfs_train on "
        f"CUDA, --device auto; simulation {_fmt_s(cpu)} on 16 cores; not yet measured on a "
        "GPU: benchmarks/train_throughput.py measures it)"
    )


def _betas(bs: Iterable[float]) -> str:
    return ", ".join(beta_label(b) for b in bs)


def beta_label(beta: float) -> str:
    """``0``, ``1/3``, ``1`` (the keys of :data:`PAPER_TABLE2`)."""
    f = Fraction(float(beta)).limit_denominator(12)
    return str(f)


def beta_tag(beta: float) -> str:
    """A file-name form of :func:`beta_label`: ``b0``, ``b1-3``, ``b1``."""
    return "b" + beta_label(beta).replace("/", "-")


def photons_tag(p: float) -> str:
    m, e = f"{float(p):.0e}".split("e")
    return f"{m}e{int(e)}"


# =============================================================================================
# Small helpers
# =============================================================================================
def _hash(obj: Any) -> str:
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=json_default)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _save_npz_atomic(path: Path, **arrays: Any) -> None:
    atomic_write_with(path, lambda tmp: np.savez(tmp, **arrays), suffix=".npz")


def _loadavg() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:  # pragma: no cover
        return None


def _cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


# =============================================================================================
# Reconstructors (the CNN through nlwfs.Reconstructor)
# =============================================================================================
def cnn_backend() -> str:
    """The CNN's backend: always ``"rust"`` (``nlwfs.Reconstructor``) since the numpy stand-in
    became the tests' oracle (``tests/numpy_cnn.py``); older result files may say ``"numpy"``."""
    return "rust"


_REC_CACHE: dict[str, Any] = {}

#: The precision at which the closed-loop tasks apply every MVM (alone and in CNN+MVM), unless a
#: spec names its own ``"precision"``: ``int16-factored`` gives the fp32 Strehl in paired runs
#: (``benchmarks/loop_precision.py``, ``benchmarks/results/loop_precision_2026-12-14_v0.5.1.txt``)
#: and
#: is the fastest MVM per call (``examples/mvm_factored.rs``).
LOOP_MVM_PRECISION = "int16-factored"


def mvm_precision(spec: dict[str, Any]) -> str | None:
    """The precision at which the reconstructor spec ``spec`` applies its MVM (None: no MVM)."""
    if spec["kind"] == "cnn":
        return None
    return str(spec.get("precision", LOOP_MVM_PRECISION))


def load_reconstructor(spec: dict[str, Any], threads: int = 1) -> Any:
    """A reconstructor from a task's ``rec`` spec (cached per process):

    - ``{"kind": "mvm", "mvm": PATH}``: a saved MVM (the paper's alpha);
    - ``{"kind": "mvm_alpha", "mvm": PATH, "alpha": A}``: that MVM's interaction matrix with
      another Tikhonov alpha;
    - ``{"kind": "cnn", "model": PATH}`` / ``{"kind": "cnn+mvm", "model": PATH, "mvm": PATH}``:
      an exported CNN (``nlwfs.Reconstructor``).

    Every MVM is applied at ``spec.get("precision", LOOP_MVM_PRECISION)``.
    """
    from .mvm import Mvm

    key = json.dumps(spec, sort_keys=True)
    if key in _REC_CACHE:
        return _REC_CACHE[key]
    kind = spec["kind"]
    prec = mvm_precision(spec) or LOOP_MVM_PRECISION
    if kind == "mvm":
        rec: Any = Mvm.load(spec["mvm"], precision=prec)
    elif kind == "mvm_alpha":
        base = Mvm.load(spec["mvm"])
        rec = Mvm.from_interaction_matrix(
            base.interaction_matrix, float(spec["alpha"]), base.config, precision=prec
        )
    elif kind in ("cnn", "cnn+mvm"):
        from .reconstructor import Reconstructor

        mvm = Mvm.load(spec["mvm"], precision=prec) if kind == "cnn+mvm" else None
        rec = Reconstructor.load(spec["model"], mvm=mvm, precision="fp32", threads=int(threads))
    else:
        raise ValueError(f"unknown reconstructor kind {kind!r}")
    if len(_REC_CACHE) > 16:
        _REC_CACHE.clear()
    _REC_CACHE[key] = rec
    return rec


# =============================================================================================
# Tasks: plain, picklable functions of (config JSON, task parameters, paths) -> results
# =============================================================================================
def loop_task(task: dict[str, Any]) -> dict[str, Any]:
    """One closed-loop grid point: ``nlwfs.closed_loop`` of ``task["config"]`` (Config JSON)
    with the reconstructor ``task["rec"]`` (see :func:`load_reconstructor`), ``task["runs"]``
    runs from ``task["seed"]``, at ``task["photons"]`` (None: the config's). Writes
    ``task["out"]`` (``.npz``: ``strehl`` and ``residual_rms`` ``(runs, iterations)`` float32,
    ``clipped``, ``meta`` JSON) atomically and returns the summary. Idempotent: an existing result
    file is read instead of recomputed."""
    from .closed_loop import closed_loop

    out = Path(task["out"])
    if out.exists():
        try:
            with np.load(out) as z:
                return json.loads(str(z["meta"]))
        except (OSError, ValueError, KeyError):
            out.unlink(missing_ok=True)
    cfg = Config.from_json(task["config"])
    rec = load_reconstructor(task["rec"])
    t0 = time.perf_counter()
    res = closed_loop(
        cfg,
        rec,
        runs=int(task["runs"]),
        seed=int(task["seed"]),
        photons="config" if task.get("photons") is None else float(task["photons"]),
        progress=False,
    )
    dt = time.perf_counter() - t0
    s = res.summary(last=int(task.get("last", 100)))
    per_run = res.strehl[:, -int(s["last"]) :].mean(axis=1) * 100.0
    meta = {
        "id": task["id"],
        "params": task.get("params", {}),
        "rec": task["rec"],
        "reconstructor": res.reconstructor,
        "runs": res.runs,
        "iterations": int(res.strehl.shape[1]),
        "seed": int(task["seed"]),
        "photons": res.photons,
        "summary": s,
        "per_run_pct": [float(x) for x in per_run],
        "elapsed_s": dt,
        "backend": _backend_of(rec),
        "mvm_precision": mvm_precision(task["rec"]),
    }
    _save_npz_atomic(
        out,
        strehl=res.strehl.astype(np.float32),
        residual_rms=res.residual_rms.astype(np.float32),
        clipped=res.clipped,
        meta=np.array(json.dumps(meta, default=json_default)),
    )
    return meta


def _backend_of(rec: Any) -> str:
    return cnn_backend()


def fig5_task(task: dict[str, Any]) -> dict[str, Any]:
    """Fig. 5 for one beta: for every input RMS ``sigma`` in ``task["rms"]``, ``task["wavefronts"]``
    DM shapes with coefficients ``N(0, sigma^2)``, measured with the config's photon noise and
    reconstructed by each reconstructor in ``task["recs"]`` (label -> spec). The figure of merit
    is the relative residual phase RMS ``rms(phi(c - c_hat)) / rms(phi(c))`` over the pupil
    (piston removed), per wavefront; returns its mean, std and 16/84 percentiles per level."""
    from .simulator import Simulator

    cfg = Config.from_json(task["config"])
    sim = Simulator(cfg)
    mask = sim.pupil_mask
    recs = {k: load_reconstructor(v) for k, v in task["recs"].items()}
    seed, nw = int(task["seed"]), int(task["wavefronts"])
    rows: list[dict[str, Any]] = []

    def phase_rms(c: NDArray[np.float32]) -> float:
        p = sim.dm_phase(c)[mask]
        return float(np.sqrt(np.mean((p - p.mean()) ** 2)))

    for k, sigma in enumerate(task["rms"]):
        g = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, k])))
        c = (g.standard_normal((nw, sim.num_actuators)) * float(sigma)).astype(np.float32)
        meas = sim.measure_batch(c, photons=cfg.photons, seed=seed, first_index=k * nw)
        rin = np.array([phase_rms(ci) for ci in c])
        for label, rec in recs.items():
            c_hat = np.asarray(rec.reconstruct_batch(meas), dtype=np.float32)
            rel = np.array([phase_rms(c[i] - c_hat[i]) for i in range(nw)]) / rin
            rows.append(
                {
                    "beta": task["beta"],
                    "rms_rad": float(sigma),
                    "input_phase_rms_rad": float(rin.mean()),
                    "reconstructor": label,
                    "relative_residual_mean": float(rel.mean()),
                    "relative_residual_std": float(rel.std(ddof=1)) if nw > 1 else 0.0,
                    "relative_residual_p16": float(np.percentile(rel, 16)),
                    "relative_residual_p84": float(np.percentile(rel, 84)),
                    "wavefronts": nw,
                }
            )
    return {
        "beta": task["beta"],
        "rows": rows,
        "backend": {k: _backend_of(r) for k, r in recs.items()},
    }


def fitting_task(task: dict[str, Any]) -> dict[str, Any]:
    """The fitting-error test for one beta (:func:`nlwfs.fitting.fitting_error_response`) of
    every reconstructor in ``task["recs"]`` (label -> spec)."""
    from .fitting import fitting_error_response

    cfg = Config.from_json(task["config"])
    recs = {k: load_reconstructor(v) for k, v in task["recs"].items()}
    rows = fitting_error_response(
        cfg,
        recs,
        r0_m=[r / 100.0 for r in task["r0_cm"]],
        screens=int(task["screens"]),
        seed=int(task["seed"]),
    )
    for r in rows:
        r["beta"] = task["beta"]
        r["r0_cm"] = r.pop("r0_m") * 100.0
    return {"beta": task["beta"], "rows": rows}


def _worker_init(threads: int) -> None:
    # Before the first use of the Rust thread pool: `threads` rayon threads per worker process.
    os.environ["RAYON_NUM_THREADS"] = str(max(1, int(threads)))
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, int(threads))))
    os.environ.setdefault("OPENBLAS_NUM_THREADS", str(max(1, int(threads))))


def run_tasks(
    fn: Callable[[dict[str, Any]], dict[str, Any]],
    tasks: Sequence[dict[str, Any]],
    workers: int,
    progress: Callable[[int], None] | None = None,
) -> list[dict[str, Any]]:
    """Map ``fn`` over ``tasks``: in this process when ``workers <= 1`` (the Rust core then uses
    every core inside each task), else on a spawn process pool of ``workers`` processes with
    ``cores // workers`` Rust threads each. Results come back in task order;
    ``progress(1)`` is called as each task finishes."""
    results: list[dict[str, Any] | None] = [None] * len(tasks)
    if not tasks:
        return []
    if workers <= 1:
        for i, t in enumerate(tasks):
            results[i] = fn(t)
            if progress:
                progress(1)
        return [r for r in results if r is not None]
    import multiprocessing as mp

    threads = max(1, _cores() // workers)
    with cf.ProcessPoolExecutor(
        workers, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(threads,)
    ) as pool:
        futs = {pool.submit(fn, t): i for i, t in enumerate(tasks)}
        try:
            for f in cf.as_completed(futs):
                results[futs[f]] = f.result()
                if progress:
                    progress(1)
        except BaseException:
            for f in futs:
                f.cancel()
            raise
    return [r for r in results if r is not None]


# =============================================================================================
# Stages
# =============================================================================================
@dataclass
class Context:
    """What a stage function sees: the plan, the output folder, the workers, a logger and the
    progress helper."""

    plan: Plan
    out: Path
    workers: int
    progress: bool
    log: Callable[[str], None]
    stage_index: int = 0
    stage_count: int = 0
    stage_name: str = ""

    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)

    def bar(self, total: int, unit: str, initial: int = 0) -> Any:
        from tqdm.auto import tqdm

        return tqdm(
            total=total,
            initial=initial,
            unit=unit,
            desc=f"[{self.stage_index}/{self.stage_count}] {self.stage_name}",
            disable=not self.progress,
            dynamic_ncols=True,
            leave=True,
            file=sys.stderr,
            smoothing=0.05,
        )


def _mvm_path(ctx: Context, beta: float, photons: float | None = None) -> Path:
    suffix = "" if photons is None else f"_ph{photons_tag(photons)}"
    return ctx.path("mvm", f"{beta_tag(beta)}{suffix}.safetensors")


def _model_path(ctx: Context, beta: float, mode: str) -> Path:
    return ctx.path("models", f"{beta_tag(beta)}_{mode.replace('+', '_')}.safetensors")


# -- dataset ----------------------------------------------------------------------------------
def stage_dataset(ctx: Context) -> dict[str, Any]:
    from . import dataset

    p = ctx.plan
    out: dict[str, Any] = {}
    for b in p.betas:
        path = ctx.path("data", f"{beta_tag(b)}.zarr")
        t0 = time.perf_counter()
        ctx.log(f"  dataset beta {beta_label(b)}: {p.samples} samples -> {path}")
        extra = {} if p.dataset_highorder is None else {"highorder": p.dataset_highorder}
        ds, made = dataset._generate(
            p.config(b),
            p.samples,
            path,
            seed=p.dataset_seed,
            rms_range=p.rms_range,
            workers=2,
            chunk_size=None,
            resume=True,
            overwrite=False,
            progress=ctx.progress,
            executor="thread",
            **extra,
        )
        out[beta_label(b)] = {
            "path": str(path),
            "samples": len(ds),
            "generated": made,
            "seconds": time.perf_counter() - t0,
            "config_hash": ds.config_hash,
        }
    return out


# -- mvm --------------------------------------------------------------------------------------
def stage_mvm(ctx: Context) -> dict[str, Any]:
    from .mvm import Mvm
    from .simulator import Simulator

    p = ctx.plan
    out: dict[str, Any] = {}
    jobs: list[tuple[float, float | None]] = [(b, None) for b in p.betas]
    base_ph = p.base_config().photons
    jobs += [(p.fig7_beta, ph) for ph in p.fig7_photons if not math.isclose(ph, base_ph)]
    bar = ctx.bar(len(jobs), "MVM")
    try:
        for b, ph in jobs:
            path = _mvm_path(ctx, b, ph)
            key = beta_label(b) + ("" if ph is None else f"@{photons_tag(ph)}")
            info = path.with_suffix(".json")
            if path.exists() and info.exists():
                out[key] = _read_json(info)
                bar.update(1)
                continue
            sim = Simulator(p.config(b))
            t0 = time.perf_counter()
            mvm = Mvm.calibrate(
                sim, photons="config" if ph is None else ph, seed=p.mvm_seed, n_val=p.mvm_n_val
            )
            dt = time.perf_counter() - t0
            atomic_write_with(path, mvm.save)
            sw = mvm.sweep
            rec = {
                "beta": beta_label(b),
                "photons": sim.config.photons if ph is None else ph,
                "alpha": mvm.alpha,
                "sweep_alphas": None if sw is None else sw[0].tolist(),
                "sweep_mse": None if sw is None else sw[1].tolist(),
                "path": str(path),
                "seconds": dt,
                "num_actuators": mvm.num_actuators,
                "num_measurements": mvm.num_measurements,
            }
            atomic_write_json(info, rec)
            out[key] = rec
            ctx.log(
                f"  MVM beta {beta_label(b)}"
                f"{'' if ph is None else f' at {ph:.0e} photons'}: alpha {mvm.alpha:.4g} "
                f"(paper rule), {dt:.1f} s"
            )
            bar.update(1)
    finally:
        bar.close()
    return out


# -- train ------------------------------------------------------------------------------------
_EPOCH_RE = re.compile(r"^epoch (\d+)/(\d+):", re.M)
MODES = ("cnn", "cnn+mvm")


def _train_command(
    ctx: Context, beta: float, mode: str, threads: int, device: str = "cpu"
) -> list[str]:
    p = ctx.plan
    model = _model_path(ctx, beta, mode)
    cmd = [
        sys.executable,
        "-m",
        "nlwfs_train",
        "--data",
        str(ctx.path("data", f"{beta_tag(beta)}.zarr")),
        "--mode",
        mode,
        "--out",
        str(model.parent),
        "--name",
        model.name[: -len(".safetensors")],
        "--epochs",
        str(p.epochs),
        "--lr-step",
        str(p.lr_step),
        "--batch-size",
        str(p.batch_size),
        "--eps",
        repr(float(p.eps)),
        "--seed",
        str(p.train_seed),
        "--threads",
        str(threads),
        "--device",
        device,
        "--precision",
        p.precision,
        "--resume",
        "--no-progress",
        "--no-onnx",
    ]
    if mode == "cnn+mvm":
        cmd += ["--mvm", str(_mvm_path(ctx, beta))]
    return cmd


def _check_training_available() -> None:
    import importlib.util

    missing = [m for m in ("nlwfs_train", "torch") if importlib.util.find_spec(m) is None]
    if missing:
        raise RuntimeError(
            f"stage train needs {' and '.join(missing)}: pip install -r training/requirements.txt "
            "&& pip install --no-deps -e training"
        )


def _cuda_devices(spec: str) -> list[str]:
    """The CUDA devices that ``Plan.device`` asks for (``[]``: train on the CPU). Asks torch in a
    subprocess: nlwfs itself never imports torch."""
    s = str(spec).strip().lower()
    if s == "cpu":
        return []
    if s not in ("auto", "cuda") and not (s.startswith("cuda:") and s[5:].isdigit()):
        raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {spec!r}")
    try:
        r = subprocess.run(
            [sys.executable, "-c", "import torch; print(torch.cuda.device_count())"],
            capture_output=True,
            text=True,
            timeout=120,
        )
        count = int(r.stdout.strip() or 0) if r.returncode == 0 else 0
    except (OSError, ValueError, subprocess.TimeoutExpired):
        count = 0
    if count == 0:
        if s != "auto":
            raise ValueError(f"device {spec!r}: torch sees no CUDA GPU here; use cpu or auto")
        return []
    if s.startswith("cuda:"):
        if int(s[5:]) >= count:
            raise ValueError(f"device {spec!r}: only {count} CUDA device(s)")
        return [s]
    return [f"cuda:{i}" for i in range(count)]


def stage_train(ctx: Context) -> dict[str, Any]:
    """Train every (beta, mode) model: on the CPU one per core at a time with one torch thread
    each (on two cores two one-thread bf16 runs beat one two-thread run: 54 vs 2 x 63 ms per
    step); with CUDA GPUs one model per GPU at a time, the cores shared among them."""
    _check_training_available()
    p = ctx.plan
    gpus = _cuda_devices(p.device)
    jobs = [(b, m) for b in p.betas for m in p.modes]
    done_info: dict[str, Any] = {}
    todo = []
    for b, m in jobs:
        marker = _model_path(ctx, b, m).with_suffix(".done.json")
        info = _read_json(marker)
        if info is not None and _model_path(ctx, b, m).exists():
            done_info[f"{beta_label(b)}/{m}"] = info
        else:
            todo.append((b, m))
    if p.models is not None:
        todo = _use_shipped(ctx, todo, done_info)
    slots = gpus or ["cpu"] * _cores()
    parallel = max(1, min(len(slots), len(todo))) if todo else 1
    threads = max(1, _cores() // parallel)
    free = list(slots[:parallel])
    total = len(jobs) * p.epochs
    bar = ctx.bar(total, "epoch", initial=len(done_info) * p.epochs)
    running: dict[tuple[float, str], tuple[subprocess.Popen[bytes], Path, float, Any]] = {}
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    env["PYTHONUNBUFFERED"] = "1"
    shown: dict[tuple[float, str], int] = {}
    queue = list(todo)
    try:
        while queue or running:
            while queue and len(running) < parallel:
                b, m = queue.pop(0)
                dev = free.pop(0)
                model = _model_path(ctx, b, m)
                model.parent.mkdir(parents=True, exist_ok=True)
                log_path = model.with_suffix(".log")
                cmd = _train_command(ctx, b, m, threads, dev)
                fh = open(log_path, "ab")  # noqa: SIM115 - closed when the process ends
                fh.write(f"\n$ {' '.join(cmd)}\n".encode())
                fh.flush()
                proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env)
                running[(b, m)] = (proc, log_path, time.perf_counter(), fh, dev)
                shown[(b, m)] = _epochs_in_log(log_path, p.epochs)
                ctx.log(
                    f"  training beta {beta_label(b)} {m} on {dev} ({threads} thread(s)), "
                    f"log {log_path}"
                )
            time.sleep(0.5)
            for key in list(running):
                proc, log_path, t0, fh, dev = running[key]
                ep = _epochs_in_log(log_path, p.epochs)
                if ep > shown[key]:
                    bar.update(ep - shown[key])
                    shown[key] = ep
                rc = proc.poll()
                if rc is None:
                    continue
                fh.close()
                del running[key]
                free.append(dev)
                b, m = key
                if rc != 0:
                    tail = log_path.read_text(errors="replace")[-2000:]
                    raise RuntimeError(
                        f"training beta {beta_label(b)} {m} failed (exit {rc}); log "
                        f"{log_path}:\n{tail}"
                    )
                model = _model_path(ctx, b, m)
                hist = _read_json(model.with_suffix("").with_suffix(".history.json")) or {}
                info = _training_info(hist, time.perf_counter() - t0, b, m, threads)
                atomic_write_json(model.with_suffix(".done.json"), info)
                done_info[f"{beta_label(b)}/{m}"] = info
                bar.update(p.epochs - shown[key])
                ctx.log(
                    f"  trained beta {beta_label(b)} {m}: best val J {info['best_val_J']:.4g} "
                    f"at epoch {info['best_epoch']} ({info['baseline_label']} "
                    f"{info['baseline_J']:.4g}), {info['seconds']:.0f} s"
                )
    except BaseException:
        for proc, _log, _t0, fh, _dev in running.values():
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
            fh.close()
        raise
    finally:
        bar.close()
    return done_info


def _use_shipped(
    ctx: Context, todo: list[tuple[float, str]], done_info: dict[str, Any]
) -> list[tuple[float, str]]:
    """Take the models of ``todo`` that the plan's models folder holds (checked against this
    run's config hash and MVM; a mismatch is an error naming it) into the run; return the rest,
    which are trained."""
    from . import shipped
    from .mvm import Mvm

    p = ctx.plan
    man = shipped.load_manifest(str(p.models))
    rest = []
    for b, m in todo:
        entry = shipped.find_entry(man, b, m)
        if entry is None:
            ctx.log(f"  beta {beta_label(b)} {m}: not in {p.models}, trained here")
            rest.append((b, m))
            continue
        mvm = Mvm.load(str(_mvm_path(ctx, b))).matrix if m == "cnn+mvm" else None
        shipped.check_entry(entry, p.config(b).hash(), mvm, what="run")
        src = Path(str(p.models)) / entry["file"]
        dst = _model_path(ctx, b, m)
        atomic_write_with(dst, lambda tmp, src=src: shutil.copyfile(src, tmp))
        hist_name = entry.get("history")
        hist: dict[str, Any] = {}
        if hist_name:
            hist = _read_json(Path(str(p.models)) / hist_name) or {}
            atomic_write_json(dst.with_suffix("").with_suffix(".history.json"), hist)
        info = _training_info(hist, float(entry.get("train_time_s") or 0.0), b, m, 0)
        info.update(
            {
                "shipped": str(p.models),
                "trained_on": entry.get("trained_on"),
                "seconds": float(entry.get("train_time_s") or info["seconds"]),
            }
        )
        if not hist.get("history"):
            info.update(
                {
                    "epochs": entry.get("epochs"),
                    "best_epoch": entry.get("best_epoch"),
                    "best_val_J": entry.get("best_val_J"),
                    "baseline_J": entry.get("baseline_J"),
                    "precision": entry.get("precision"),
                    "device": entry.get("device"),
                }
            )
        atomic_write_json(dst.with_suffix(".done.json"), info)
        done_info[f"{beta_label(b)}/{m}"] = info
        ctx.log(
            f"  beta {beta_label(b)} {m}: shipped model {src} (trained on "
            f"{entry.get('trained_on')}, {entry.get('epochs')} epochs), not trained here"
        )
    return rest


def _epochs_in_log(path: Path, epochs: int) -> int:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return 0
    # The log is appended across resumes: the last "epoch k/E" line counts.
    last = 0
    for m in _EPOCH_RE.finditer(text):
        last = int(m.group(1))
    return min(last, epochs)


def _training_info(hist: dict, seconds: float, beta: float, mode: str, threads: int) -> dict:
    h = hist.get("history") or []
    base = hist.get("baseline") or {}
    best = min(h, key=lambda e: e["val_loss"]) if h else {}
    return {
        "beta": beta_label(beta),
        "mode": mode,
        "epochs": len(h),
        "best_epoch": best.get("epoch"),
        "best_val_J": best.get("val_loss", float("nan")),
        "baseline_J": base.get("zero_val_loss", float("nan")),
        "baseline_label": "MVM alone" if mode == "cnn+mvm" else "zero output",
        "val_J": [e["val_loss"] for e in h],
        "train_J": [e["train_loss"] for e in h],
        "train_seconds": sum(e.get("epoch_s", 0.0) for e in h),
        "seconds": seconds,
        "threads": threads,
        "device": h[-1].get("device", "cpu") if h else None,
        "precision": h[-1].get("precision") if h else None,
        "samples_per_s": h[-1].get("samples_per_s") if h else None,
    }


# -- fig5 -------------------------------------------------------------------------------------
def _rec_specs(ctx: Context, beta: float) -> dict[str, dict[str, Any]]:
    """The reconstructors of one beta: the MVM and the plan's models."""
    mvm = str(_mvm_path(ctx, beta))
    specs: dict[str, dict[str, Any]] = {MVM: {"kind": "mvm", "mvm": mvm}}
    if "cnn" in ctx.plan.modes:
        specs[CNN] = {"kind": "cnn", "model": str(_model_path(ctx, beta, "cnn"))}
    if "cnn+mvm" in ctx.plan.modes:
        specs[CNN_MVM] = {
            "kind": "cnn+mvm",
            "model": str(_model_path(ctx, beta, "cnn+mvm")),
            "mvm": mvm,
        }
    return specs


def stage_fig5(ctx: Context) -> dict[str, Any]:
    p = ctx.plan
    tasks = [
        {
            "beta": beta_label(b),
            "config": p.config(b).to_json(),
            "recs": _rec_specs(ctx, b),
            "rms": list(p.fig5_rms),
            "wavefronts": p.fig5_wavefronts,
            "seed": p.fig5_seed,
        }
        for b in p.fig5_betas
    ]
    bar = ctx.bar(len(tasks), "beta")
    try:
        res = run_tasks(fig5_task, tasks, min(ctx.workers, len(tasks)), bar.update)
    finally:
        bar.close()
    rows = [r for t in res for r in t["rows"]]
    backend = sorted({v for t in res for v in t["backend"].values()})
    atomic_write_json(ctx.path("fig5", "results.json"), {"rows": rows, "backend": backend})
    return {"rows": len(rows), "backend": backend}


# -- fitting ----------------------------------------------------------------------------------
def stage_fitting(ctx: Context) -> dict[str, Any]:
    """The fitting-error test of every model (and the MVM) for each beta that has models."""
    p = ctx.plan
    tasks = [
        {
            "beta": beta_label(b),
            "config": p.config(b).to_json(),
            "recs": _rec_specs(ctx, b),
            "r0_cm": list(p.fitting_r0_cm),
            "screens": p.fitting_screens,
            "seed": p.fitting_seed,
        }
        for b in p.betas
    ]
    bar = ctx.bar(len(tasks), "beta")
    try:
        res = run_tasks(fitting_task, tasks, min(ctx.workers, len(tasks)), bar.update)
    finally:
        bar.close()
    rows = [r for t in res for r in t["rows"]]
    atomic_write_json(ctx.path("fitting", "results.json"), {"rows": rows})
    return {"rows": len(rows)}


# -- closed-loop grids ------------------------------------------------------------------------
def _loop_config(p: Plan, beta: float, r0_cm: float, v: float) -> Config:
    return p.config(beta).replace(r0_m=r0_cm / 100.0, wind_ms=float(v), iterations=p.iterations)


def _cond_key(beta: float, r0: float, v: float, photons: float) -> str:
    return f"{beta_tag(beta)}_r{r0:g}_v{v:g}_ph{photons_tag(photons)}"


def _scan_conditions(ctx: Context) -> list[dict[str, Any]]:
    """Every (beta, r0, v, photons) that needs a tuned MVM, with the base (paper-rule) MVM."""
    p = ctx.plan
    ph0 = p.base_config().photons
    conds = [
        {"beta": b, "r0": r, "v": v, "photons": ph0, "mvm": str(_mvm_path(ctx, b))}
        for b, r, v in p.conditions()
    ]
    for ph in p.fig7_fluxes():
        for r, v in p.fig7_conditions:
            mvm = _mvm_path(ctx, p.fig7_beta, None if math.isclose(ph, ph0) else ph)
            conds.append({"beta": p.fig7_beta, "r0": r, "v": v, "photons": ph, "mvm": str(mvm)})
    return conds


def _paper_alpha(mvm_path: str) -> float:
    info = _read_json(Path(mvm_path).with_suffix(".json"))
    if info is None:
        raise FileNotFoundError(f"no MVM info next to {mvm_path}: run stage mvm")
    return float(info["alpha"])


def alpha_scan_tasks(ctx: Context) -> list[dict[str, Any]]:
    """Closed-loop tasks of the alpha scan: every scan condition x alpha factor, ``scan_runs``
    runs from ``scan_seed`` (separate from the reported runs' seed)."""
    p = ctx.plan
    ph0 = p.base_config().photons
    tasks = []
    for c in _scan_conditions(ctx):
        a0 = _paper_alpha(c["mvm"])
        cfg = _loop_config(p, c["beta"], c["r0"], c["v"])
        key = _cond_key(c["beta"], c["r0"], c["v"], c["photons"])
        for f in p.alpha_factors:
            tasks.append(
                {
                    "id": f"{key}_f{f:g}",
                    "params": {
                        "beta": beta_label(c["beta"]),
                        "r0_cm": c["r0"],
                        "v_ms": c["v"],
                        "photons": c["photons"],
                        "alpha_factor": f,
                        "alpha": a0 * f,
                        "paper_alpha": a0,
                        "condition": key,
                    },
                    "config": cfg.to_json(),
                    "rec": {"kind": "mvm_alpha", "mvm": c["mvm"], "alpha": a0 * f},
                    "runs": p.scan_runs,
                    "seed": p.scan_seed,
                    "photons": None if math.isclose(c["photons"], ph0) else c["photons"],
                    "last": p.last,
                    "out": str(ctx.path("alpha_scan", "tasks", f"{key}_f{f:g}.npz")),
                }
            )
    return tasks


def _run_grid(ctx: Context, tasks: list[dict[str, Any]], unit: str) -> list[dict[str, Any]]:
    done = sum(1 for t in tasks if Path(t["out"]).exists())
    if done:
        ctx.log(f"  {done} of {len(tasks)} tasks already done (resuming)")
    bar = ctx.bar(len(tasks), unit, initial=done)
    todo = [t for t in tasks if not Path(t["out"]).exists()]
    try:
        run_tasks(loop_task, todo, ctx.workers, bar.update)
    finally:
        bar.close()
    return [loop_task(t) for t in tasks]  # all exist now: reads the result files


def stage_alpha_scan(ctx: Context) -> dict[str, Any]:
    tasks = alpha_scan_tasks(ctx)
    res = _run_grid(ctx, tasks, "task")
    best: dict[str, dict[str, Any]] = {}
    rows = []
    for r in res:
        prm, s = r["params"], r["summary"]
        row = {
            **prm,
            "strehl_mean_pct": s["strehl_mean_pct"],
            "strehl_std_pct": s["strehl_std_pct"],
        }
        rows.append(row)
        cur = best.get(prm["condition"])
        if cur is None or row["strehl_mean_pct"] > cur["strehl_mean_pct"]:
            best[prm["condition"]] = row
    atomic_write_json(ctx.path("alpha_scan", "results.json"), {"rows": rows, "best": best})
    return {"tasks": len(tasks), "conditions": len(best)}


def _best_alphas(ctx: Context) -> dict[str, dict[str, Any]]:
    d = _read_json(ctx.path("alpha_scan", "results.json"))
    if d is None:
        raise FileNotFoundError("no alpha scan results: run stage alpha_scan")
    return d["best"]


def _recs_for_condition(
    ctx: Context, beta: float, mvm_path: Path, best: dict[str, Any] | None, recs: Sequence[str]
) -> dict[str, dict[str, Any]]:
    specs = _rec_specs(ctx, beta)
    specs[MVM] = {"kind": "mvm", "mvm": str(mvm_path)}
    out = {k: specs[k] for k in recs if k in specs}
    if MVM_TUNED in recs and best is not None and not math.isclose(best["alpha_factor"], 1.0):
        out[MVM_TUNED] = {"kind": "mvm_alpha", "mvm": str(mvm_path), "alpha": best["alpha"]}
    return out


def _loop_tasks(
    ctx: Context,
    stage: str,
    conds: Iterable[tuple[float, float, float, float, Path]],
    recs: Sequence[str],
) -> list[dict[str, Any]]:
    p = ctx.plan
    ph0 = p.base_config().photons
    best = _best_alphas(ctx)
    tasks = []
    for b, r, v, ph, mvm_path in conds:
        key = _cond_key(b, r, v, ph)
        cfg = _loop_config(p, b, r, v)
        for label, spec in _recs_for_condition(ctx, b, mvm_path, best.get(key), recs).items():
            name = f"{key}_{re.sub(r'[^A-Za-z0-9_]', '', label.replace('+', '_'))}"
            tasks.append(
                {
                    "id": name,
                    "params": {
                        "beta": beta_label(b),
                        "r0_cm": r,
                        "v_ms": v,
                        "photons": ph,
                        "reconstructor": label,
                        "alpha": spec.get("alpha"),
                        "condition": key,
                    },
                    "config": cfg.to_json(),
                    "rec": spec,
                    "runs": p.runs,
                    "seed": p.loop_seed,
                    "photons": None if math.isclose(ph, ph0) else ph,
                    "last": p.last,
                    "out": str(ctx.path(stage, "tasks", f"{name}.npz")),
                }
            )
    return tasks


def table2_tasks(ctx: Context) -> list[dict[str, Any]]:
    """Closed-loop tasks of Table 2: every condition x {MVM, MVM (tuned alpha), CNN, CNN+MVM}
    (the tuned MVM only where its alpha differs from the paper rule's)."""
    p = ctx.plan
    ph0 = p.base_config().photons
    conds = [(b, r, v, ph0, _mvm_path(ctx, b)) for b, r, v in p.conditions()]
    return _loop_tasks(ctx, "table2", conds, (MVM, MVM_TUNED, CNN, CNN_MVM))


def fig7_tasks(ctx: Context) -> list[dict[str, Any]]:
    """Closed-loop tasks of Fig. 7: every flux x condition x {MVM (paper alpha at that flux),
    MVM (tuned alpha), CNN+MVM (trained at the configured flux)}."""
    p = ctx.plan
    ph0 = p.base_config().photons
    conds = [
        (p.fig7_beta, r, v, ph, _mvm_path(ctx, p.fig7_beta, None if math.isclose(ph, ph0) else ph))
        for ph in p.fig7_fluxes()
        for r, v in p.fig7_conditions
    ]
    return _loop_tasks(ctx, "fig7", conds, (MVM, MVM_TUNED, CNN_MVM))


def outer_scale_tasks(ctx: Context) -> list[dict[str, Any]]:
    """The paper-rule MVM in the Table 2 conditions of :meth:`Plan.outer_scale_conditions` with
    the outer scale ``Plan.outer_scale_check_m`` (the same seeds and runs as Table 2, so the
    difference to Table 2's MVM row is paired)."""
    p = ctx.plan
    tasks = []
    for b, r, v in p.outer_scale_conditions():
        l0 = float(p.outer_scale_check_m)  # type: ignore[arg-type]
        cfg = _loop_config(p, b, r, v).replace(outer_scale_m=l0)
        key = f"{_cond_key(b, r, v, p.base_config().photons)}_L0{l0:g}"
        spec = {"kind": "mvm", "mvm": str(_mvm_path(ctx, b))}
        tasks.append(
            {
                "id": f"{key}_MVM",
                "params": {
                    "beta": beta_label(b),
                    "r0_cm": r,
                    "v_ms": v,
                    "photons": p.base_config().photons,
                    "reconstructor": MVM,
                    "outer_scale_m": l0,
                    "condition": key,
                },
                "config": cfg.to_json(),
                "rec": spec,
                "runs": p.runs,
                "seed": p.loop_seed,
                "photons": None,
                "last": p.last,
                "out": str(ctx.path("outer_scale", "tasks", f"{key}_MVM.npz")),
            }
        )
    return tasks


def stage_outer_scale(ctx: Context) -> dict[str, Any]:
    tasks = outer_scale_tasks(ctx)
    res = _run_grid(ctx, tasks, "task") if tasks else []
    rows = [
        {
            **r["params"],
            "alpha": _paper_alpha(r["rec"]["mvm"]),
            "strehl_mean_pct": r["summary"]["strehl_mean_pct"],
            "strehl_std_pct": r["summary"]["strehl_std_pct"],
            "per_run_pct": r["per_run_pct"],
            "runs": r["runs"],
            "iterations": r["iterations"],
        }
        for r in res
    ]
    atomic_write_json(ctx.path("outer_scale", "results.json"), {"rows": rows})
    return {"tasks": len(tasks), "rows": len(rows)}


def _grid_rows(ctx: Context, stage: str, res: list[dict[str, Any]]) -> list[dict[str, Any]]:
    best = _best_alphas(ctx)
    rows = []
    for r in res:
        prm, s = r["params"], r["summary"]
        alpha = prm.get("alpha")
        if alpha is None:
            alpha = r["rec"].get("alpha")
        if alpha is None and r["rec"]["kind"] in ("mvm", "cnn+mvm"):
            alpha = _paper_alpha(r["rec"]["mvm"])
        rows.append(
            {
                **prm,
                "alpha": alpha,
                "strehl_mean_pct": s["strehl_mean_pct"],
                "strehl_std_pct": s["strehl_std_pct"],
                "residual_rms_rad": s["residual_rms_rad"],
                "clipped_per_run": s["clipped_per_run"],
                "runs": r["runs"],
                "iterations": r["iterations"],
                "per_run_pct": r["per_run_pct"],
                "backend": r["backend"],
                "mvm_precision": r.get("mvm_precision", mvm_precision(r["rec"])),
                "elapsed_s": r["elapsed_s"],
                "task": r["id"],
            }
        )
    # The tuned MVM where the scan kept the paper's alpha: the MVM row itself.
    for r in list(rows):
        if r["reconstructor"] != MVM:
            continue
        b = best.get(r["condition"])
        if b is not None and math.isclose(b["alpha_factor"], 1.0):
            rows.append({**r, "reconstructor": MVM_TUNED, "same_as": MVM})
    atomic_write_json(ctx.path(stage, "results.json"), {"rows": rows})
    return rows


def stage_table2(ctx: Context) -> dict[str, Any]:
    tasks = table2_tasks(ctx)
    rows = _grid_rows(ctx, "table2", _run_grid(ctx, tasks, "task"))
    return {"tasks": len(tasks), "rows": len(rows)}


def stage_fig7(ctx: Context) -> dict[str, Any]:
    tasks = fig7_tasks(ctx)
    rows = _grid_rows(ctx, "fig7", _run_grid(ctx, tasks, "task"))
    return {"tasks": len(tasks), "rows": len(rows)}


# -- report -----------------------------------------------------------------------------------
def stage_report(ctx: Context) -> dict[str, Any]:
    from .report import write_report

    stamps = {s.name: _read_json(_stamp_path(ctx.out, s.name)) for s in STAGES}
    return write_report(ctx.out, ctx.plan, stamps)


# =============================================================================================
# The stage graph and the runner
# =============================================================================================
@dataclass(frozen=True)
class Stage:
    """One cached stage: ``deps`` (upstream stage names), ``plan_fields`` (the plan entries its
    results depend on), ``outputs`` (paths under ``--out`` it owns, cleared when its inputs
    change) and ``version`` (bumped when its code changes what it computes)."""

    name: str
    deps: tuple[str, ...]
    plan_fields: tuple[str, ...]
    outputs: tuple[str, ...]
    fn: Callable[[Context], dict[str, Any]]
    help: str
    version: int = 1


_OPTIONAL_FIELDS = frozenset({"dataset_highorder", "models"})
#: Fields that count in a stage's inputs only when they differ from their default, so that
#: adding them kept old stamps valid.
_DEFAULT_OMITTED = {"modes": ("cnn", "cnn+mvm")}
_LOOP_FIELDS = ("table2_betas", "r0_cm", "wind_ms", "iterations", "last")
_F7_FIELDS = ("fig7_beta", "fig7_conditions", "fig7_photons")
STAGES: tuple[Stage, ...] = (
    Stage(
        "dataset",
        (),
        (
            "samples",
            "dataset_seed",
            "rms_range",
            "dataset_highorder",
            "fig5_betas",
            "table2_betas",
            "fig7_beta",
        ),
        ("data",),
        stage_dataset,
        "training sets, one per beta",
    ),
    Stage(
        "mvm",
        (),
        ("mvm_seed", "mvm_n_val", "fig5_betas", "table2_betas", *_F7_FIELDS),
        ("mvm",),
        stage_mvm,
        "interaction matrices and the paper-rule alpha",
    ),
    Stage(
        "train",
        ("dataset", "mvm"),
        (
            "epochs",
            "lr_step",
            "batch_size",
            "eps",
            "precision",
            "train_seed",
            "models",
            "modes",
        ),
        ("models",),
        stage_train,
        "CNN and CNN+MVM per beta (nlwfs_train)",
    ),
    Stage(
        "fig5",
        ("mvm", "train"),
        ("fig5_betas", "fig5_rms", "fig5_wavefronts", "fig5_seed"),
        ("fig5",),
        stage_fig5,
        "residual RMS vs input RMS",
    ),
    Stage(
        "fitting",
        ("mvm", "train"),
        ("fitting_r0_cm", "fitting_screens", "fitting_seed"),
        ("fitting",),
        stage_fitting,
        "fitting-error response of every model (loop safety)",
    ),
    Stage(
        "alpha_scan",
        ("mvm",),
        (*_LOOP_FIELDS, *_F7_FIELDS, "alpha_factors", "scan_runs", "scan_seed"),
        ("alpha_scan",),
        stage_alpha_scan,
        "closed-loop alpha scan of the MVM (tuned MVM)",
    ),
    Stage(
        "table2",
        ("mvm", "train", "alpha_scan"),
        (*_LOOP_FIELDS, "runs", "loop_seed"),
        ("table2",),
        stage_table2,
        "closed-loop Strehl grid (paper Table 2)",
    ),
    Stage(
        "fig7",
        ("mvm", "train", "alpha_scan"),
        (*_LOOP_FIELDS, *_F7_FIELDS, "runs", "loop_seed"),
        ("fig7",),
        stage_fig7,
        "photon-flux sweep (paper Fig. 7)",
    ),
    Stage(
        "outer_scale",
        ("mvm",),
        (*_LOOP_FIELDS, "runs", "loop_seed", "outer_scale_check_m", "outer_scale_r0_cm"),
        ("outer_scale",),
        stage_outer_scale,
        "MVM rows with another outer scale (does L0 matter?)",
    ),
    Stage(
        "report",
        (
            "dataset",
            "mvm",
            "train",
            "fig5",
            "fitting",
            "alpha_scan",
            "table2",
            "fig7",
            "outer_scale",
        ),
        ("last",),
        ("report.md", "figures", "csv", "results.json"),
        stage_report,
        "report.md, figures, CSV/JSON",
    ),
)
_BY_NAME = {s.name: s for s in STAGES}


def _stamp_path(out: Path, name: str) -> Path:
    return out / "stages" / f"{name}.stamp.json"


def _pending_path(out: Path, name: str) -> Path:
    return out / "stages" / f"{name}.pending.json"


def stage_inputs(plan: Plan, out: Path, stage: Stage) -> dict[str, Any]:
    """What a stage's results depend on (hashed into its stamp)."""
    from . import __version__

    pd = plan.to_dict()
    upstream = {}
    for d in stage.deps:
        st = _read_json(_stamp_path(out, d))
        upstream[d] = None if st is None else st.get("run_id")
    return {
        "stage": stage.name,
        "stage_version": stage.version,
        "nlwfs_version": __version__,
        "preset": plan.preset,
        "configs": {beta_label(b): plan.config(b).hash() for b in plan.betas},
        # Optional entries count only when set, so that adding one keeps old stamps valid.
        "plan": {
            k: pd[k]
            for k in stage.plan_fields
            if not (k in _OPTIONAL_FIELDS and pd[k] is None)
            and not (k in _DEFAULT_OMITTED and tuple(pd[k]) == _DEFAULT_OMITTED[k])
        },
        "upstream": upstream,
    }


def _clear_outputs(out: Path, stage: Stage) -> None:
    for rel in stage.outputs:
        p = (out / rel).resolve()
        if out.resolve() not in p.parents:
            raise ValueError(f"refusing to delete {p}: outside {out}")
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def _closure(names: Iterable[str]) -> list[str]:
    want: set[str] = set()

    def add(n: str) -> None:
        if n in want:
            return
        want.add(n)
        for d in _BY_NAME[n].deps:
            add(d)

    for n in names:
        add(n)
    return [s.name for s in STAGES if s.name in want]


@dataclass
class RunResult:
    """What :func:`run` did: per stage ``"ran"``, ``"resumed"`` or ``"skipped"``, the seconds
    each stage took, and the report's findings."""

    status: dict[str, str]
    seconds: dict[str, float]
    out: Path
    findings: dict[str, Any] = field(default_factory=dict)


def run(
    plan: Plan,
    out: str | os.PathLike[str],
    force: Iterable[str] = (),
    stages: Iterable[str] | None = None,
    workers: int | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> RunResult:
    """Run the stages of ``plan`` into ``out``: ``stages`` (default all) plus their upstream
    stages, skipping those whose stamp matches their inputs; ``force`` redoes the named
    stages (and so, through their new run ids, everything downstream of them). ``workers``:
    processes for the closed-loop and Fig. 5 tasks; the default, 1, runs them in this process,
    where the Rust core spreads each task's runs over all cores (on 2 cores: 22 s for 4 tasks,
    against 32 s on a pool of 2 one-thread processes). Training always runs one model per
    core."""
    out = Path(out)
    logf = log or (lambda s: print(s, file=sys.stderr, flush=True))
    force = list(force)
    for n in [*force, *(stages or [])]:
        if n not in _BY_NAME:
            raise ValueError(f"unknown stage {n!r}; stages: {', '.join(_BY_NAME)}")
    requested = list(stages) if stages is not None else [s.name for s in STAGES]
    selected = _closure([*requested, *force])
    forced = set(force)
    nworkers = 1 if workers is None else max(1, int(workers))
    out.mkdir(parents=True, exist_ok=True)
    with _lock(out):
        return _run_locked(plan, out, selected, forced, nworkers, progress, logf)


@contextlib.contextmanager
def _lock(out: Path) -> Iterator[None]:
    """One ``run`` per output folder at a time (an advisory ``flock`` on ``out/.lock``)."""
    fh = open(out / ".lock", "a+")  # noqa: SIM115 - closed below
    try:
        try:
            import fcntl

            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - not POSIX
            pass
        except OSError:
            raise RuntimeError(f"another nlwfs reproduce is running in {out}") from None
        yield
    finally:
        fh.close()


def _run_locked(
    plan: Plan,
    out: Path,
    selected: list[str],
    forced: set[str],
    nworkers: int,
    progress: bool,
    logf: Callable[[str], None],
) -> RunResult:
    ctx = Context(plan=plan, out=out, workers=nworkers, progress=progress, log=logf)
    status: dict[str, str] = {}
    seconds: dict[str, float] = {}
    logf(
        f"nlwfs reproduce: preset {plan.preset!r} (config {plan.base_config().hash()}), "
        f"out {out}, stages {', '.join(selected)}, {nworkers} worker(s) on {_cores()} core(s)"
    )
    for i, name in enumerate(selected, 1):
        st = _BY_NAME[name]
        inputs = stage_inputs(plan, out, st)
        h = _hash(inputs)
        stamp = _read_json(_stamp_path(out, name))
        if name not in forced and stamp is not None and stamp.get("inputs_hash") == h:
            status[name] = "skipped"
            seconds[name] = 0.0
            logf(f"[{i}/{len(selected)}] {name}: up to date (stamp {stamp.get('run_id')})")
            continue
        pending = _read_json(_pending_path(out, name))
        resume = name not in forced and pending is not None and pending.get("inputs_hash") == h
        _stamp_path(out, name).unlink(missing_ok=True)
        if not resume:
            _clear_outputs(out, st)
        started = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        prev = float(pending.get("elapsed_before_s", 0.0)) if resume and pending else 0.0
        atomic_write_json(
            _pending_path(out, name),
            {"inputs_hash": h, "started": started, "elapsed_before_s": prev},
        )
        why = "resuming" if resume else ("forced" if name in forced else "running")
        logf(f"[{i}/{len(selected)}] {name}: {why} ({st.help})")
        ctx.stage_index, ctx.stage_count, ctx.stage_name = i, len(selected), name
        t0 = time.perf_counter()
        try:
            summary = st.fn(ctx)
        except BaseException:
            el = time.perf_counter() - t0
            atomic_write_json(
                _pending_path(out, name),
                {"inputs_hash": h, "started": started, "elapsed_before_s": prev + el},
            )
            raise
        dt = time.perf_counter() - t0
        atomic_write_json(
            _stamp_path(out, name),
            {
                "format": STAGE_FORMAT,
                "stage": name,
                "inputs_hash": h,
                "inputs": inputs,
                "run_id": uuid.uuid4().hex[:12],
                "started": started,
                "finished": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "elapsed_s": dt + prev,
                "resumed": bool(resume),
                "workers": nworkers,
                # 1-minute load average at the end: timings on a shared machine need it.
                "loadavg_1min": _loadavg(),
                "summary": summary,
            },
        )
        _pending_path(out, name).unlink(missing_ok=True)
        status[name] = "resumed" if resume else "ran"
        seconds[name] = dt
        logf(f"[{i}/{len(selected)}] {name}: done in {_fmt_s(dt)}")
    findings = {}
    rep = _read_json(_stamp_path(out, "report"))
    if rep is not None:
        findings = (rep.get("summary") or {}).get("findings", {})
    return RunResult(status=status, seconds=seconds, out=out, findings=findings)


# =============================================================================================
# Command line
# =============================================================================================
def _cmd_reproduce(args: argparse.Namespace) -> int:
    plan = plan_for(args.preset)
    if args.set:
        over = dict(plan.config_overrides)
        for item in args.set:
            if "=" not in item:
                raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
            k, v = item.split("=", 1)
            try:
                over[k] = json.loads(v)
            except json.JSONDecodeError:
                over[k] = v
        plan = plan.replace(config_overrides=over)
        plan.base_config()  # validate now
    for item in getattr(args, "plan", None) or ():
        plan = plan.with_setting(item)
    if getattr(args, "device", None):
        if args.device != "auto":
            _cuda_devices(args.device)  # refuse a bad or absent device now
        plan = plan.replace(device=args.device)
    if getattr(args, "precision", None):
        plan = plan.replace(precision=args.precision)
    if getattr(args, "models", None):
        from .shipped import load_manifest

        load_manifest(args.models)  # refuse a missing or damaged folder now
        plan = plan.replace(models=str(Path(args.models).resolve()))
    stages = None
    if args.stages:
        stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    out = Path(args.out or f"runs/{plan.preset}")
    t0 = time.perf_counter()
    try:
        res = run(
            plan,
            out,
            force=args.force or (),
            stages=stages,
            workers=args.workers,
            progress=not args.no_progress,
        )
    except RuntimeError as e:
        print(f"nlwfs reproduce: error: {e}", file=sys.stderr)
        print(f"nlwfs reproduce: rerun the same command to resume ({out})", file=sys.stderr)
        return 1
    dt = time.perf_counter() - t0
    print(
        f"\nnlwfs reproduce: {_fmt_s(dt)}; " + ", ".join(f"{k} {v}" for k, v in res.status.items())
    )
    if (out / "report.md").exists():
        print(f"report: {out / 'report.md'}")
    for claim in (res.findings or {}).get("claims", []):
        v = claim["pass"]
        print(f"  [{'n/a' if v is None else 'PASS' if v else 'FAIL'}] {claim['claim']}")
    return 0


def add_cli(
    subparsers: Any,
    add_config_args: Callable[..., None] | None = None,
    config_from_args: Callable[..., Config] | None = None,
) -> None:
    """Register ``nlwfs reproduce``."""
    s = subparsers.add_parser(
        "reproduce",
        help="run the paper's experiments (dataset -> MVM -> training -> Fig. 5, Table 2, "
        "Fig. 7) and write report.md",
        description=__doc__.split("\n\n")[0],
    )
    s.add_argument("--preset", default="quick", choices=sorted(PLANS), help="plan (default quick)")
    s.add_argument("--out", help="output folder (default runs/<preset>)")
    s.add_argument(
        "--force",
        action="append",
        metavar="STAGE",
        choices=[st.name for st in STAGES],
        help="redo STAGE and everything downstream of it (repeatable)",
    )
    s.add_argument(
        "--stages",
        metavar="A,B",
        help=f"run only these stages (and what they need): {','.join(_BY_NAME)}",
    )
    s.add_argument(
        "--workers",
        type=int,
        help="processes for the closed-loop grid tasks (default 1: in this process, the Rust "
        "core using every core per task; N > 1: a pool of N processes)",
    )
    s.add_argument(
        "--set",
        action="append",
        metavar="FIELD=VALUE",
        help="override a config field of the preset (repeatable)",
    )
    s.add_argument(
        "--plan",
        action="append",
        metavar="FIELD=VALUE",
        help="change a plan setting (repeatable; VALUE as JSON), e.g. --plan epochs=30 --plan "
        '\'dataset_highorder={"fraction": 0.25, "r0_range_m": [0.1, 0.4]}\'; the stages '
        "that depend on it rerun",
    )
    s.add_argument(
        "--device",
        help="training device: auto (default: the CUDA GPUs when torch sees any, else the "
        "CPU), cpu, cuda, cuda:N",
    )
    s.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16", "fp16"),
        help="training precision (default auto: bf16 on a GPU and on CPUs with bf16 units, "
        "fp32 elsewhere); part of the training stage's cache key",
    )
    s.add_argument(
        "--models",
        metavar="DIR",
        help="use the shipped models in DIR (manifest.json, e.g. models/paper) instead of "
        "training them; each must match this run's config and MVM, else an error names the "
        "difference; models DIR lacks are trained",
    )
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.set_defaults(func=_cmd_reproduce)
