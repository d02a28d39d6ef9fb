"""Closed-loop AO simulation (Rust core): frozen-flow atmosphere, DM, g-ODWFS with photon noise,
a pluggable reconstructor and a leaky integrator with one frame of delay.

``closed_loop(config, reconstructor, runs=20, seed=0)`` runs ``runs`` independent realisations
(run ``r`` depends only on ``(seed, r)``) in parallel on all cores and returns a
:class:`LoopResult` with the per-step Strehl ratio and residual RMS.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import _native
from ._args import integer
from ._memory import require
from .config import Config

__all__ = ["LoopResult", "closed_loop"]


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
    ph = config.photons if photons == "config" else photons
    if ph is not None:
        ph = float(ph)
        if not np.isfinite(ph) or ph <= 0 or ph > 1e18:
            raise ValueError(f"`photons` must be in (0, 1e18] or None, got {photons!r}")
    # Strehl and RMS traces (float64) in the core, their NumPy copies and the concatenation.
    require(runs * config.iterations * 8 * 2 * 3, f"closed_loop of {runs} x {config.iterations}")
    kind, obj = _native_reconstructor(reconstructor, config)
    name = getattr(reconstructor, "name", None) or (
        reconstructor if isinstance(reconstructor, str) else kind
    )
    # Python callables hold the GIL per call: run them one at a time.
    batch = 1 if kind == "python" else max(1, _native.num_threads())
    strehl, rms, clipped = [], [], []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=runs, desc=f"closed loop ({name})", unit="run", leave=False)
    try:
        for r0 in range(0, runs, batch):
            k = min(batch, runs - r0)
            s, m, c = _native.closed_loop_runs(config.core_json(), kind, obj, int(seed), r0, k, ph)
            strehl.append(s)
            rms.append(m)
            clipped.append(c)
            if bar is not None:
                bar.update(k)
    finally:
        if bar is not None:
            bar.close()
    return LoopResult(
        config=config,
        reconstructor=str(name),
        seed=int(seed),
        photons=ph,
        strehl=np.concatenate(strehl),
        residual_rms=np.concatenate(rms),
        clipped=np.concatenate(clipped).astype(np.int64),
    )
