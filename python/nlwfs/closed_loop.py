"""Closed-loop AO simulation (Rust core): frozen-flow atmosphere, DM, g-ODWFS with photon noise,
a pluggable reconstructor and a leaky integrator with one frame of delay.

``closed_loop(config, reconstructor, runs=20, seed=0)`` runs ``runs`` independent realisations
(run ``r`` depends only on ``(seed, r)``) in parallel on all cores and returns a
:class:`LoopResult` with the per-step Strehl ratio and residual RMS.
"""

from __future__ import annotations

import json
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _native
from ._args import integer
from ._args import photons as photons_arg
from ._memory import require
from .config import Config

__all__ = ["LoopRecording", "LoopResult", "closed_loop", "record_closed_loop"]


@dataclass
class LoopResult:
    """Strehl ratio and residual RMS of every step of every run."""

    config: Config
    reconstructor: str
    seed: int
    photons: float | None
    #: On-axis Strehl ratio at the sensing wavelength, ``(runs, iterations)``.
    strehl: NDArray[np.float32]
    #: Piston-removed residual phase RMS over the pupil (rad), ``(runs, iterations)``.
    residual_rms: NDArray[np.float32]
    #: Clipped actuator updates per run, ``(runs,)``.
    clipped: NDArray[np.int64]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return self.strehl.shape[0]

    def summary(self, last: int = 100) -> dict[str, float]:
        """Mean and standard deviation over runs of each run's mean Strehl over the last
        ``last`` iterations (the paper's Table 2 statistic), in per cent. ``last`` must be a
        positive integer (more than the run has means all of it)."""
        if isinstance(last, bool) or not isinstance(last, int | np.integer) or last < 1:
            raise ValueError(f"last must be a positive integer, got {last!r}")
        last = min(int(last), self.strehl.shape[1])
        per_run = self.strehl[:, -last:].mean(axis=1) * 100.0
        rms = self.residual_rms[:, -last:].mean(axis=1)
        return {
            "strehl_mean_pct": float(per_run.mean()),
            "strehl_std_pct": float(per_run.std(ddof=1)) if len(per_run) > 1 else 0.0,
            "residual_rms_rad": float(rms.mean()),
            "clipped_per_run": float(self.clipped.mean()),
            "last": float(last),
            "runs": float(self.runs),
        }

    def __repr__(self) -> str:
        s = self.summary()
        return (
            f"LoopResult({self.reconstructor}, {self.runs} runs x {self.strehl.shape[1]} steps: "
            f"Strehl {s['strehl_mean_pct']:.1f} +- {s['strehl_std_pct']:.1f} % over the last "
            f"{int(s['last'])})"
        )

    def to_json(self) -> str:
        return json.dumps(
            {
                "config": self.config.to_dict(),
                "reconstructor": self.reconstructor,
                "seed": self.seed,
                "photons": self.photons,
                "summary": self.summary(),
                **self.extra,
            }
        )


def _native_reconstructor(reconstructor: Any, config: Config) -> tuple[str, Any]:
    if isinstance(reconstructor, str):
        if reconstructor in ("oracle", "perfect"):
            return "oracle", None
        raise ValueError(
            f"unknown reconstructor {reconstructor!r}: pass an nlwfs.Mvm, an "
            "nlwfs.Reconstructor, 'oracle', or a callable map -> coefficients"
        )
    native = getattr(reconstructor, "_native_loop_reconstructor", None)
    if native is not None:
        return native(config)
    if callable(reconstructor):
        return "python", _wrap_callable(reconstructor)
    raise ValueError(f"cannot use {type(reconstructor).__name__} as a reconstructor")


def _wrap_callable(fn: Callable[[NDArray[np.float32]], Any]) -> Callable[..., Any]:
    def call(meas: NDArray[np.float32]) -> NDArray[np.float32]:
        out = np.asarray(fn(meas), dtype=np.float32)
        return np.ascontiguousarray(out.reshape(-1))

    return call


def _label(reconstructor: Any, kind: str) -> str:
    name = getattr(reconstructor, "name", None)
    return str(name or (reconstructor if isinstance(reconstructor, str) else kind))


def _in_batches(
    runs: int, batch: int, desc: str, progress: bool, call: Callable[[int, int], Any]
) -> list[Any]:
    """``call(first, count)`` over runs ``0 .. runs`` in batches of ``batch``, with a bar."""
    out = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=runs, desc=desc, unit="run", leave=False)
    try:
        for r0 in range(0, runs, batch):
            k = min(batch, runs - r0)
            out.append(call(r0, k))
            if bar is not None:
                bar.update(k)
    finally:
        if bar is not None:
            bar.close()
    return out


def closed_loop(
    config: Config,
    reconstructor: Any,
    runs: int = 20,
    seed: int = 0,
    photons: float | None | str = "config",
    progress: bool = True,
) -> LoopResult:
    """Run ``runs`` closed-loop simulations of ``config.iterations`` steps at ``config.loop_hz``.

    ``reconstructor``: an :class:`nlwfs.Mvm`, an :class:`nlwfs.Reconstructor`, ``"oracle"`` (the
    least-squares DM fit of the true residual: the fitting-error limit), or a Python callable
    taking the ``(2, m, m)`` normalised differences and returning ``(n_act,)`` coefficients (slow;
    for research). ``photons``: ``"config"`` uses ``config.photons``; ``None`` is noiseless.

    An MVM runs at the precision it was loaded with. For sweeps, ``Mvm.load(path,
    precision="int16-factored")`` (or ``"int16"``) gives the same Strehl: paired runs
    (``benchmarks/loop_precision.py``: 12 runs, 600 iterations, last 300, v = 10 m/s) differ
    from fp32 by +0.012 +- 0.008 (int16-factored) and +0.001 +- 0.007 (int16) percentage points
    at r0 = 10 cm, -0.006 +- 0.002 and -0.001 +- 0.002 at 20 cm; ``"int8"`` by -1.19 +- 0.50
    and -0.28 +- 0.07 (nlwfs 0.5.1, 2-core Sapphire Rapids VM, 2026-12-14).
    ``benchmarks/loop_vs_hcipy.py`` times them per iteration on one core (nlwfs 0.5.1, same
    machine, busy period: fp32 1.87-1.92 ms, int16 1.38-1.43, int16-factored 1.15-1.17).
    """
    if not isinstance(config, Config):
        raise ValueError(f"`config` must be an nlwfs.Config, got {type(config).__name__}")
    runs = integer("runs", runs, 1, 1_000_000)
    seed = integer("seed", seed)
    ph = photons_arg(photons, config)
    # Strehl and RMS traces (float64) in the core, their NumPy copies and the concatenation.
    require(runs * config.iterations * 8 * 2 * 3, f"closed_loop of {runs} x {config.iterations}")
    kind, obj = _native_reconstructor(reconstructor, config)
    name = _label(reconstructor, kind)
    # Python callables hold the GIL per call: run them one at a time.
    batch = 1 if kind == "python" else max(1, _native.num_threads())
    parts = _in_batches(
        runs,
        batch,
        f"closed loop ({name})",
        progress,
        lambda r0, k: _native.closed_loop_runs(config.core_json(), kind, obj, int(seed), r0, k, ph),
    )
    strehl, rms, clipped = (list(x) for x in zip(*parts, strict=True))
    return LoopResult(
        config=config,
        reconstructor=name,
        seed=int(seed),
        photons=ph,
        strehl=np.concatenate(strehl),
        residual_rms=np.concatenate(rms),
        clipped=np.concatenate(clipped).astype(np.int64),
    )


@dataclass
class LoopRecording:
    """Training data recorded in closed loop (:func:`record_closed_loop`): for every recorded
    step, the sensor frame the reconstructor saw and the best DM command for it."""

    config: Config
    reconstructor: str
    seed: int
    photons: float | None
    #: Recorded steps of each run: ``skip, skip + every, ...``.
    skip: int
    every: int
    #: Tikhonov weight of the target fit, relative to the mean diagonal of ``F^T W F``.
    regularisation: float
    #: The sensor frame of each recorded step (normalised differences, photon noise included),
    #: ``(N, 2, m, m)`` float32: the layout of :meth:`nlwfs.Simulator.measure`.
    measurements: NDArray[np.float32]
    #: The target of each step, ``(N, n_act)`` float32 (rad per influence function): the
    #: least-squares DM fit of that step's residual phase over the pupil.
    coefficients: NDArray[np.float32]
    #: Run number and step of each record, ``(N,)``.
    run: NDArray[np.int64]
    step: NDArray[np.int64]
    #: Piston-removed RMS of each recorded step's residual phase (rad), ``(N,)``.
    residual_rms: NDArray[np.float32]
    #: Strehl ratio of every step of every run, ``(runs, iterations)``: the same as
    #: :func:`closed_loop` gives for these runs (recording does not perturb the loop).
    strehl: NDArray[np.float32]

    def __len__(self) -> int:
        return int(self.run.shape[0])

    def __repr__(self) -> str:
        return (
            f"LoopRecording({self.reconstructor}, {len(self)} frames from {self.strehl.shape[0]} "
            f"runs: steps {self.skip}, {self.skip + self.every}, ... of {self.strehl.shape[1]})"
        )


def record_closed_loop(
    config: Config,
    reconstructor: Any,
    runs: int = 4,
    seed: int = 0,
    every: int = 10,
    skip: int = 0,
    first_run: int = 0,
    photons: float | None | str = "config",
    regularisation: float = 1e-2,
    progress: bool = True,
) -> LoopRecording:
    """Run the closed loop and record training data from it (issue #21: data that contains what
    the loop shows, which DM shapes alone do not: fitting error, aliasing, the residual's own
    statistics). Runs ``first_run .. first_run + runs`` are those of :func:`closed_loop` with
    the same ``seed`` (bit for bit); of each, steps ``skip, skip + every, ...`` are kept with,
    as the target, the least-squares DM fit of the step's true residual phase (the command the
    reconstructor should have given). ``regularisation``: the fit's Tikhonov weight relative to
    the mean diagonal of ``F^T W F``. The default 1e-2 damps the DM modes that barely change
    the pupil phase, in which the plain fit returns whatever the loop integrated there (the
    sensor cannot see them either): at the quick size, MVM loop at r0 = 30 cm, the targets' RMS
    is 7.5 rad per actuator at 1e-9, 1.4 at 1e-3, 0.34 at 1e-2, against a residual of 0.46 rad
    RMS; the fit of a 0.54 rad RMS DM shape leaves 0.014 rad at 1e-2 (0.003 at 1e-9). The
    target fits the residual less its pupil mean: the sensor is blind to piston. Retraining a
    reconstructor on the frames of its own loop, and repeating, is how SPECULA trains its CNN
    reconstructor.

    ``reconstructor``: an :class:`nlwfs.Mvm`, an :class:`nlwfs.Reconstructor` or ``"oracle"``
    (native ones only: a Python callable would be called with the GIL per step).
    ``nlwfs.dataset.write_recording`` stores the result as a dataset that ``nlwfs train`` reads.
    """
    if not isinstance(config, Config):
        raise ValueError(f"`config` must be an nlwfs.Config, got {type(config).__name__}")
    runs = integer("runs", runs, 1, 1_000_000)
    seed = integer("seed", seed)
    every = integer("every", every, 1, 10**9)
    skip = integer("skip", skip, 0, 10**12)
    first_run = integer("first_run", first_run, 0, 2**63 - 1)
    if isinstance(regularisation, bool) or not isinstance(regularisation, numbers.Real):
        raise ValueError(f"`regularisation` must be a number, got {regularisation!r}")
    regularisation = float(regularisation)
    if not 1e-12 <= regularisation <= 1.0:
        raise ValueError(f"`regularisation` must be in [1e-12, 1], got {regularisation!r}")
    ph = photons_arg(photons, config)
    kind, obj = _native_reconstructor(reconstructor, config)
    if kind == "python":
        raise ValueError(
            "record_closed_loop needs a native reconstructor (nlwfs.Mvm, nlwfs.Reconstructor or "
            "'oracle'), not a Python callable"
        )
    name = _label(reconstructor, kind)
    m, iters = config.output_pixels, config.iterations
    per_run = -(-(iters - skip) // every) if skip < iters else 0
    # Per batch: the core's records, their NumPy copies; overall: the concatenation (at most
    # actuators_across^2 actuators, so no Simulator is built just for this estimate).
    n_act = config.actuators_across**2
    require(
        runs * per_run * (2 * m * m + n_act) * 4 * 3 + runs * iters * 4 * 3,
        f"record_closed_loop of {runs} runs x {per_run} frames",
    )
    parts = _in_batches(
        runs,
        max(1, _native.num_threads()),
        f"recording ({name})",
        progress,
        lambda r0, k: _native.closed_loop_record(
            config.core_json(),
            kind,
            obj,
            int(seed),
            first_run + r0,
            k,
            skip,
            every,
            ph,
            regularisation,
        ),
    )
    cat = [np.concatenate([p[i] for p in parts]) for i in range(6)]
    return LoopRecording(
        config=config,
        reconstructor=name,
        seed=int(seed),
        photons=ph,
        skip=skip,
        every=every,
        regularisation=regularisation,
        measurements=cat[0].reshape(-1, 2, m, m),
        coefficients=cat[1],
        run=cat[2].astype(np.int64),
        step=cat[3].astype(np.int64),
        residual_rms=cat[4],
        strehl=cat[5],
    )
