"""The training loop: Adam, relative loss, L1 on fc, step LR decay, best-model selection,
atomic per-epoch checkpoints, exact resume, NaN/inf guard, progress bar and training curves."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .data import DEFAULT_BLOCK_BYTES, MODES, Batch, TrainingData
from .loss import relative_loss, relative_loss_numpy
from .model import ReconstructorCNN, count_parameters

__all__ = [
    "CHECKPOINT_FORMAT",
    "SCHEDULES",
    "NonFiniteLossError",
    "RunPaths",
    "TrainConfig",
    "TrainResult",
    "default_schedule",
    "evaluate",
    "load_checkpoint",
    "train",
]

CHECKPOINT_FORMAT = "nlwfs_train.checkpoint/1"

# Default (epochs, lr_step_epochs) per config preset name. The paper halves the learning rate
# every 20 epochs (its total is not stated); the quick preset follows the quick-preset study
# (20 epochs, halved every 5), which fits the 15-minute budget on two cores.
SCHEDULES: dict[str, tuple[int, int]] = {"paper": (100, 20), "quick": (20, 5)}

# Fields that change the arithmetic: a resumed run must agree on them.
_MATH_FIELDS = (
    "mode",
    "batch_size",
    "lr",
    "lr_step_epochs",
    "lr_gamma",
    "l1",
    "eps",
    "seed",
    "bf16",
    "head_batchnorm",
)


def default_schedule(config_name: str | None) -> tuple[int, int]:
    return SCHEDULES.get(str(config_name), SCHEDULES["paper"])


@dataclass
class TrainConfig:
    mode: str = "cnn"
    epochs: int = 100
    batch_size: int = 64
    lr: float = 1e-3  # Adam defaults (Kingma & Ba): lr 1e-3, betas (0.9, 0.999), eps 1e-8
    lr_step_epochs: int = 20
    lr_gamma: float = 0.5
    l1: float = 1e-6  # L1 strength on fc.weight (sum |w|, added to the loss)
    eps: float = 0.01  # loss epsilon (0.01 for simulations)
    seed: int = 0
    bf16: bool = False  # bf16 autocast for the training forward/backward (validation in fp32)
    head_batchnorm: bool = False  # BatchNorm after the 1x1 convolution (see model.py)
    val_batch_size: int = 256
    # Runtime settings, free to change on resume.
    threads: int | None = None
    progress: bool = True
    block_bytes: int = DEFAULT_BLOCK_BYTES
    export: bool = True
    onnx: bool = True
    calibration_samples: int = 2048
    calibration_percentile: float = 99.99

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("epochs", "batch_size", "lr_step_epochs", "val_batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "lr_gamma", "eps"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not (math.isfinite(self.l1) and self.l1 >= 0):
            raise ValueError(f"l1 must be >= 0, got {self.l1}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or infinite; the last good checkpoint is left untouched."""


@dataclass
class RunPaths:
    out_dir: Path
    name: str

    def _p(self, suffix: str) -> Path:
        return self.out_dir / f"{self.name}{suffix}"

    @property
    def checkpoint(self) -> Path:
        return self._p(".ckpt.pt")

    @property
    def history(self) -> Path:
        return self._p(".history.json")

    @property
    def curves(self) -> Path:
        return self._p(".curves.png")

    @property
    def model(self) -> Path:
        return self._p(".safetensors")

    @property
    def onnx(self) -> Path:
        return self._p(".onnx")


def default_name(mode: str) -> str:
    return mode.replace("+", "_")


@dataclass
class TrainResult:
    paths: RunPaths
    model: ReconstructorCNN  # the best model (eval mode)
    best_val_loss: float
    best_epoch: int
    epochs: int
    history: list[dict[str, Any]]
    baseline: dict[str, float]
    elapsed_s: float
    exported: dict[str, Any] | None = field(default=None)


# -- checkpoints -------------------------------------------------------------------------------
def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` then fsync and ``os.replace(tmp, path)``: a reader sees the old file or the
    new one, never a partial one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    _atomic_write(path, lambda tmp: torch.save(state, tmp))


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not an nlwfs_train checkpoint ({CHECKPOINT_FORMAT})")
    return ck


def _check_resumable(ck: dict[str, Any], cfg: TrainConfig, data_id: dict, mvm_id: Any) -> None:
    problems = []
    old = ck["train_config"]
    for k in _MATH_FIELDS:
        if old.get(k) != getattr(cfg, k):
            problems.append(f"{k}: checkpoint {old.get(k)!r}, now {getattr(cfg, k)!r}")
    for k, v in data_id.items():
        if ck["data"].get(k) != v:
            problems.append(f"data {k}: checkpoint {ck['data'].get(k)!r}, now {v!r}")
    old_mvm = (ck.get("mvm") or {}).get("matrix_sha256")
    new_mvm = (mvm_id or {}).get("matrix_sha256")
    if old_mvm != new_mvm:
        problems.append(f"MVM matrix: checkpoint {old_mvm}, now {new_mvm}")
    if problems:
        raise ValueError(
            "cannot resume, the run differs from the checkpoint: " + "; ".join(problems)
        )


# -- evaluation --------------------------------------------------------------------------------
def evaluate(
    model: torch.nn.Module, data: TrainingData, indices: np.ndarray, eps: float, batch_size: int
) -> tuple[float, float]:
    """Mean relative loss J of ``model`` (fp32, eval mode) on ``indices``, and the J of a zero
    CNN output (cnn+mvm: MVM alone; cnn: predicting zeros)."""
    was_training = model.training
    model.eval()
    total, zero, count = 0.0, 0.0, 0
    with torch.inference_mode():
        for b in data.eval_batches(indices, batch_size):
            pred = model(torch.from_numpy(b.x)).numpy()
            total += float(relative_loss_numpy(pred, b.target, b.c_power, eps).sum())
            zero += float(relative_loss_numpy(0.0 * b.target, b.target, b.c_power, eps).sum())
            count += b.x.shape[0]
    model.train(was_training)
    return total / count, zero / count


# -- plotting ----------------------------------------------------------------------------------
def plot_history(history: list[dict[str, Any]], baseline: dict[str, float], path: Path) -> None:
    """Training curves (train and validation J per epoch, log scale) as a PNG; Agg canvas, no
    pyplot global state."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.2), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ep = [h["epoch"] for h in history]
    ax.plot(ep, [h["train_loss"] for h in history], "o-", ms=3, label="train J")
    ax.plot(ep, [h["val_loss"] for h in history], "s-", ms=3, label="validation J")
    best = min(history, key=lambda h: h["val_loss"])
    ax.plot([best["epoch"]], [best["val_loss"]], "k*", ms=10, label=f"best (epoch {best['epoch']})")
    if "zero_val_loss" in baseline:
        label = "MVM alone" if baseline.get("mode") == "cnn+mvm" else "zero output"
        ax.axhline(baseline["zero_val_loss"], color="gray", ls="--", lw=1, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("relative loss J")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax2 = ax.twinx()
    ax2.plot(ep, [h["lr"] for h in history], color="tab:green", alpha=0.4, lw=1)
    ax2.set_yscale("log")
    ax2.set_ylabel("learning rate", color="tab:green")
    fig.tight_layout()
    _atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))


def _write_json(path: Path, obj: Any) -> None:
    def write(tmp: Path) -> None:
        tmp.write_text(json.dumps(obj, indent=1) + "\n")

    _atomic_write(path, write)


# -- training ----------------------------------------------------------------------------------
def train_step(
    model: ReconstructorCNN, opt: torch.optim.Optimizer, b: Batch, cfg: TrainConfig
) -> tuple[float, float]:
    """One optimiser step on batch ``b``; returns (J, L1 term). A non-finite loss returns
    before the update (the weights stay as they were)."""
    x = torch.from_numpy(b.x)
    target = torch.from_numpy(b.target)
    c_power = torch.from_numpy(b.c_power)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
        pred = model(x)
    j = relative_loss(pred, target, c_power, cfg.eps)
    loss = j
    reg = torch.zeros(())
    if cfg.l1 > 0:
        reg = cfg.l1 * model.fc.weight.abs().sum()
        loss = j + reg
    jf, rf = float(j.detach()), float(reg.detach())
    if not (math.isfinite(jf) and math.isfinite(rf)):
        return jf, rf
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return jf, rf


def _log_default(msg: str) -> None:
    tqdm.write(msg)


def train(
    data: TrainingData,
    out_dir: str | os.PathLike,
    cfg: TrainConfig,
    name: str | None = None,
    resume: bool = False,
    overwrite: bool = False,
    callback: Callable[[int, int], None] | None = None,
    log: Callable[[str], None] = _log_default,
) -> TrainResult:
    """Train (or resume) one model on ``data`` and, if ``cfg.export``, export the best one.

    Files in ``out_dir`` (``name`` defaults to ``cnn`` / ``cnn_mvm``): ``NAME.ckpt.pt`` (after
    every epoch), ``NAME.history.json``, ``NAME.curves.png``, ``NAME.safetensors``, ``NAME.onnx``.
    ``callback(epoch, batch)`` runs after every optimiser step (epoch from 0).
    Raises ``NonFiniteLossError`` on a NaN/inf loss, leaving the last checkpoint as it was."""
    if cfg.mode != data.mode:
        raise ValueError(f"training mode {cfg.mode} but the data was prepared for {data.mode}")
    paths = RunPaths(Path(out_dir), name or default_name(cfg.mode))
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    data_id = data.identity()
    mvm_id = data.mvm.identity() if (data.mvm is not None and cfg.mode == "cnn+mvm") else None
    # Temporary files of a run killed while writing (the real files are intact).
    for stale in paths.out_dir.glob(f".{paths.name}.*.tmp-*"):
        stale.unlink(missing_ok=True)

    model = ReconstructorCNN(data.n, data.num_modes, cfg.head_batchnorm, seed=cfg.seed)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
    start_epoch, best_val, best_epoch, elapsed = 0, math.inf, 0, 0.0
    best_state: dict[str, torch.Tensor] | None = None
    history: list[dict[str, Any]] = []
    baseline: dict[str, Any] = {}

    if paths.checkpoint.exists() and resume:
        ck = load_checkpoint(paths.checkpoint)
        _check_resumable(ck, cfg, data_id, mvm_id)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        torch.set_rng_state(ck["rng"]["torch"])
        start_epoch, best_val, best_epoch = ck["epoch"], ck["best_val_loss"], ck["best_epoch"]
        best_state, history = ck["best_model"], list(ck["history"])
        baseline, elapsed = dict(ck["baseline"]), float(ck["elapsed_s"])
        log(f"resuming {paths.checkpoint} after epoch {start_epoch} (best val J {best_val:.5g})")
    elif paths.checkpoint.exists() and not overwrite:
        raise FileExistsError(
            f"{paths.checkpoint} exists: pass --resume to continue it or --overwrite to restart"
        )
    elif resume:
        log(f"no checkpoint at {paths.checkpoint}; starting from scratch")

    nparam = count_parameters(model)
    log(
        f"{cfg.mode}: {nparam:,} trainable parameters (input 2x{data.n}x{data.n}, "
        f"{data.num_modes} modes, BatchNorm after 1x1 conv: {cfg.head_batchnorm}); "
        f"{data.train_indices.size} train / {data.val_indices.size} val samples, "
        f"{torch.get_num_threads()} threads{', bf16 autocast' if cfg.bf16 else ''}"
    )
    if not baseline:
        _, zero = evaluate(model, data, data.val_indices, cfg.eps, cfg.val_batch_size)
        baseline = {"zero_val_loss": zero, "mode": cfg.mode}
        what = "MVM alone" if cfg.mode == "cnn+mvm" else "zero output"
        log(f"validation J of {what}: {zero:.5g}")

    nb = data.num_train_batches(cfg.batch_size)
    last_plot = -math.inf
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        lr = opt.param_groups[0]["lr"]
        sum_j, sum_l1, count = 0.0, 0.0, 0
        bar = tqdm(
            total=nb,
            desc=f"epoch {epoch + 1}/{cfg.epochs}",
            unit="batch",
            disable=not cfg.progress,
            leave=False,
            dynamic_ncols=True,
        )
        try:
            for i, b in enumerate(data.train_batches(epoch, cfg.seed, cfg.batch_size)):
                j, reg = train_step(model, opt, b, cfg)
                if not (math.isfinite(j) and math.isfinite(reg)):
                    raise NonFiniteLossError(
                        f"non-finite loss at epoch {epoch + 1}, batch {i + 1} (J {j}, L1 {reg});"
                        " training stopped before the update. The last good checkpoint "
                        f"({_ck_desc(paths, epoch)}) is kept. Check the data for NaN/inf, lower "
                        "--lr, or train without --bf16."
                    )
                bs = b.x.shape[0]
                sum_j += j * bs
                sum_l1 += reg * bs
                count += bs
                bar.update(1)
                if i % 10 == 0:
                    bar.set_postfix(J=f"{sum_j / count:.4g}", refresh=False)
                if callback is not None:
                    callback(epoch, i)
        finally:
            bar.close()
        train_time = time.perf_counter() - t0
        val, _ = evaluate(model, data, data.val_indices, cfg.eps, cfg.val_batch_size)
        if not math.isfinite(val):
            raise NonFiniteLossError(
                f"non-finite validation loss ({val}) after epoch {epoch + 1}; training stopped. "
                f"The last good checkpoint ({_ck_desc(paths, epoch)}) is kept."
            )
        sched.step()
        improved = val < best_val
        if improved:
            best_val, best_epoch = val, epoch + 1
            best_state = copy.deepcopy(model.state_dict())
        dt = time.perf_counter() - t0
        elapsed += dt
        history.append(
            {
                "epoch": epoch + 1,
                "train_loss": sum_j / count,
                "train_l1": sum_l1 / count,
                "val_loss": val,
                "lr": lr,
                "train_s": train_time,
                "epoch_s": dt,
                "best": improved,
            }
        )
        state = {
            "format": CHECKPOINT_FORMAT,
            "train_config": dataclasses.asdict(cfg),
            "data": data_id,
            "mvm": mvm_id,
            "epoch": epoch + 1,
            "model": model.state_dict(),
            "best_model": best_state,
            "best_epoch": best_epoch,
            "best_val_loss": best_val,
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "history": history,
            "baseline": baseline,
            "elapsed_s": elapsed,
            "rng": {"torch": torch.get_rng_state()},
            "versions": {"torch": str(torch.__version__)},
        }
        _save_checkpoint(paths.checkpoint, state)
        _write_json(paths.history, {"baseline": baseline, "history": history})
        # The PNG costs ~0.3 s: redraw it at most every 30 s, and after the last epoch.
        if epoch + 1 == cfg.epochs or time.perf_counter() - last_plot > 30.0:
            plot_history(history, baseline, paths.curves)
            last_plot = time.perf_counter()
        log(
            f"epoch {epoch + 1}/{cfg.epochs}: train J {sum_j / count:.5g} (+L1 "
            f"{sum_l1 / count:.3g}), val J {val:.5g}{' *' if improved else ''}, lr {lr:.3g}, "
            f"{train_time:.1f} s train + {dt - train_time:.1f} s val"
        )

    if best_state is None:
        raise ValueError("no epoch was trained (epochs <= checkpoint epoch and no best model)")
    best = ReconstructorCNN(data.n, data.num_modes, cfg.head_batchnorm, seed=0)
    best.load_state_dict(best_state)
    best.eval()
    result = TrainResult(
        paths=paths,
        model=best,
        best_val_loss=best_val,
        best_epoch=best_epoch,
        epochs=len(history),
        history=history,
        baseline=baseline,
        elapsed_s=elapsed,
    )
    if cfg.export:
        from .export import export_model

        result.exported = export_model(
            best,
            data,
            paths.model,
            onnx_path=paths.onnx if cfg.onnx else None,
            eps=cfg.eps,
            summary=training_summary(result, cfg),
            calibration_samples=cfg.calibration_samples,
            calibration_percentile=cfg.calibration_percentile,
            log=log,
        )
    return result


def _ck_desc(paths: RunPaths, epoch: int) -> str:
    if epoch == 0 or not paths.checkpoint.exists():
        return "none written yet"
    return f"{paths.checkpoint}, epoch {epoch}"


def training_summary(result: TrainResult, cfg: TrainConfig) -> dict[str, Any]:
    h = result.history
    return {
        "epochs": result.epochs,
        "best_epoch": result.best_epoch,
        "best_val_loss": result.best_val_loss,
        "zero_cnn_val_loss": result.baseline.get("zero_val_loss"),
        "train_time_s": round(result.elapsed_s, 3),
        "mean_epoch_s": round(result.elapsed_s / max(1, len(h)), 3),
        "batch_size": cfg.batch_size,
        "optimizer": f"Adam(lr={cfg.lr:g}, betas=(0.9, 0.999), eps=1e-8)",
        "lr_schedule": f"x{cfg.lr_gamma:g} every {cfg.lr_step_epochs} epochs",
        "l1_fc": cfg.l1,
        "seed": cfg.seed,
        "bf16": cfg.bf16,
        "threads": torch.get_num_threads(),
        "torch": str(torch.__version__),
        "val_loss": [round(x["val_loss"], 6) for x in h],
        "train_loss": [round(x["train_loss"], 6) for x in h],
    }
