"""The training loop: Adam, relative loss, L1 on fc, step LR decay, best-model selection,
atomic per-epoch checkpoints, exact resume, NaN/inf guard, progress bar and training curves.

It runs where ``TrainConfig.device`` says (CPU or a CUDA GPU, see ``device.py``) in the
precision the hardware computes natively (``precision="auto"``), on the split read once into
memory (``data.ResidentData``; streamed from the store when it does not fit), and under
``torchrun`` as DistributedDataParallel with synchronised BatchNorm: each process takes a share
of every global batch and the loss is scaled so that the update equals the single-process one for
the same global batch, up to float rounding. Checkpoints hold CPU tensors and resume on any
device."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from nlwfs._io import atomic_write_with
from tqdm.auto import tqdm

from .data import (
    DEFAULT_BLOCK_BYTES,
    MODES,
    Batch,
    ResidentData,
    TensorBatch,
    TrainingData,
    _share,
    available_memory,
)
from .device import (
    PRECISIONS,
    Dist,
    autocast_dtype,
    dist_from_env,
    init_distributed,
    parse_device,
    resolve_device,
    resolve_precision,
)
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
    "head_batchnorm",
    "init",
)
IN_MEMORY = ("auto", "on", "off")
COMPILE_MODES = ("", "default", "reduce-overhead", "max-autotune")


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
    head_batchnorm: bool = False  # BatchNorm after the 1x1 convolution (see model.py)
    #: Validation batch (None: 64 on the CPU, where 256 took 2x longer per sample on a Zen 3
    #: (cache-bound: 1.58 against 0.81 ms at the quick size, one thread); 1024 on CUDA).
    val_batch_size: int | None = None
    # Runtime settings, free to change on resume (each epoch's history records what ran).
    #: auto | cpu | cuda | cuda:N (auto: CUDA when available).
    device: str = "auto"
    #: auto | fp32 | bf16 | fp16: autocast dtype of the training forward/backward (validation
    #: in fp32); auto = bf16 on CUDA and on CPUs with bf16 units, fp32 elsewhere.
    precision: str = "auto"
    #: auto | on | off: read the split into memory once (auto: when it fits in half the free
    #: memory; on the GPU when training there and it fits in half its free memory).
    in_memory: str = "auto"
    #: torch.compile the model: "" (off), "default", "reduce-overhead" (CUDA graphs: one
    #: replay per step instead of ~100 kernel launches), "max-autotune"; True means
    #: "default". Eager fallback, with a message, where compiling fails.
    compile: bool | str = ""
    threads: int | None = None
    progress: bool = True
    block_bytes: int = DEFAULT_BLOCK_BYTES
    export: bool = True
    onnx: bool = True
    calibration_samples: int = 2048
    calibration_percentile: float = 99.99
    #: A checkpoint (``<name>.ckpt.pt``) whose best weights start this run instead of the
    #: seeded initialisation: retraining a model on new data (e.g. frames recorded in its own
    #: closed loop, ``nlwfs dataset record``). The optimiser and schedule start afresh. "" = off.
    init: str = ""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("epochs", "batch_size", "lr_step_epochs", "val_batch_size"):
            if getattr(self, name) is not None and int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "lr_gamma", "eps"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not (math.isfinite(self.l1) and self.l1 >= 0):
            raise ValueError(f"l1 must be >= 0, got {self.l1}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")
        if str(self.precision).lower() not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.in_memory not in IN_MEMORY:
            raise ValueError(f"in_memory must be one of {IN_MEMORY}, got {self.in_memory!r}")
        parse_device(self.device)  # availability is checked when training starts
        if self.compile is True:
            self.compile = "default"
        elif self.compile is False or self.compile is None:
            self.compile = ""
        if self.compile not in COMPILE_MODES:
            raise ValueError(f"compile must be one of {COMPILE_MODES}, got {self.compile!r}")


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
    new one, never a partial one (``nlwfs._io``)."""
    atomic_write_with(path, write)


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
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    for k in _MATH_FIELDS:
        was = old.get(k, defaults[k])  # fields newer than the checkpoint had their default
        if was != getattr(cfg, k):
            problems.append(f"{k}: checkpoint {was!r}, now {getattr(cfg, k)!r}")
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


def _init_from(
    module: torch.nn.Module,
    path: str,
    data: TrainingData,
    cfg: TrainConfig,
    log: Callable[[str], None],
) -> None:
    """Load the best weights of the checkpoint at ``path`` into ``module`` (a ``ValueError``
    names what differs: mode, image size, modes, head BatchNorm)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--init: no checkpoint at {p}")
    ck = load_checkpoint(p)
    old = ck["train_config"]
    state = ck.get("best_model") or ck["model"]
    problems = [
        f"{k}: {path} has {old.get(k)!r}, this run {getattr(cfg, k)!r}"
        for k in ("mode", "head_batchnorm")
        if old.get(k) != getattr(cfg, k)
    ]
    own = module.state_dict()
    shapes = [
        f"{k}: {tuple(v.shape)} vs {tuple(own[k].shape)}"
        for k, v in state.items()
        if k in own and tuple(v.shape) != tuple(own[k].shape)
    ]
    if shapes:
        problems.append(
            f"weights of another size (image {data.n} px, {data.num_modes} modes here): "
            + ", ".join(shapes[:3])
        )
    if problems or set(state) != set(own):
        raise ValueError(f"--init {path} does not fit this run: " + "; ".join(problems or ["keys"]))
    module.load_state_dict(state)
    log(
        f"initialised from {p} (its best, epoch {ck.get('best_epoch')}, val J "
        f"{ck.get('best_val_loss', float('nan')):.5g} on its own data)"
    )


# -- evaluation --------------------------------------------------------------------------------
def _module_device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


def evaluate(
    model: torch.nn.Module, data: TrainingData, indices: np.ndarray, eps: float, batch_size: int
) -> tuple[float, float]:
    """Mean relative loss J of ``model`` (fp32, eval mode) on ``indices`` streamed from
    ``data``, and the J of a zero CNN output (cnn+mvm: MVM alone; cnn: predicting zeros)."""
    was_training = model.training
    model.eval()
    dev = _module_device(model)
    total, zero, count = 0.0, 0.0, 0
    with torch.inference_mode():
        for b in data.eval_batches(indices, batch_size):
            pred = model(torch.from_numpy(b.x).to(dev)).float().cpu().numpy()
            total += float(relative_loss_numpy(pred, b.target, b.c_power, eps).sum())
            zero += float(relative_loss_numpy(0.0 * b.target, b.target, b.c_power, eps).sum())
            count += b.x.shape[0]
    model.train(was_training)
    return total / count, zero / count


def evaluate_resident(
    model: torch.nn.Module, res: ResidentData, eps: float, batch_size: int, dist: Dist | None = None
) -> tuple[float, float]:
    """:func:`evaluate` on the resident validation split: float64 sums on the device, one host
    transfer at the end; under ``torchrun`` each process takes a share and the sums are
    all-reduced."""
    dist = dist or Dist()
    was_training = model.training
    model.eval()
    dev = _module_device(model)
    sums = torch.zeros(3, dtype=torch.float64, device=dev)
    with torch.inference_mode():
        for b in res.val_batches(batch_size, dist.rank, dist.world):
            pred = model(b.x).double()
            t = b.target.double()
            den = b.c_power.double() + eps
            sums[0] += (torch.mean(torch.square(t - pred), dim=1) / den).sum()
            sums[1] += (torch.mean(torch.square(t), dim=1) / den).sum()
            sums[2] += b.size
    model.train(was_training)
    if dist.active:
        import torch.distributed as td

        sums = sums.clone()
        td.all_reduce(sums)
    total, zero, count = sums.cpu().tolist()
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
def _as_tensor_batch(b: Batch | TensorBatch, device: torch.device) -> TensorBatch:
    if isinstance(b, TensorBatch):
        return b
    return TensorBatch(
        torch.from_numpy(b.x).to(device),
        torch.from_numpy(b.target).to(device),
        torch.from_numpy(b.c_power).to(device),
    )


class _Stepper:
    """One optimiser step: forward under autocast, relative loss (+ L1 on fc), backward, Adam.

    Single process: the loss is the batch mean. Under DDP each process holds a share of a global
    batch of ``G`` rows; its loss is ``world / G`` times the sum of its per-sample J, so that
    DDP's gradient average is the global batch mean (also for a short last batch). Returns the
    global batch's mean J and the L1 term as detached 0-d tensors. With ``check`` (the CPU: a
    free host sync) a non-finite loss returns before the update."""

    def __init__(
        self,
        model: torch.nn.Module,
        module: ReconstructorCNN,
        opt: torch.optim.Optimizer,
        cfg: TrainConfig,
        device: torch.device,
        precision: str,
        dist: Dist,
    ) -> None:
        self.model, self.module, self.opt, self.cfg = model, module, opt, cfg
        self.device, self.dist = device, dist
        self.dtype = autocast_dtype(precision)
        self.scaler = torch.amp.GradScaler("cuda") if precision == "fp16" else None
        self.check = device.type != "cuda"

    def __call__(self, b: TensorBatch) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        with torch.autocast(
            self.device.type, dtype=self.dtype or torch.bfloat16, enabled=self.dtype is not None
        ):
            pred = self.model(b.x)
        if self.dist.active:
            import torch.distributed as td

            local = relative_loss(pred, b.target, b.c_power, cfg.eps) * b.size  # the sum
            g = b.global_size or b.size
            j = local * (self.dist.world / g)
            j_log = local.detach().clone()
            td.all_reduce(j_log)
            j_log = j_log / g
        else:
            j = relative_loss(pred, b.target, b.c_power, cfg.eps)
            j_log = j.detach()
        loss = j
        reg = torch.zeros((), device=self.device)
        if cfg.l1 > 0:
            reg = cfg.l1 * self.module.fc.weight.abs().sum()
            loss = j + reg
        if self.check and not (math.isfinite(float(j_log)) and math.isfinite(float(reg.detach()))):
            return j_log, reg.detach()
        self.opt.zero_grad(set_to_none=True)
        if self.scaler is not None:
            self.scaler.scale(loss).backward()
            self.scaler.step(self.opt)
            self.scaler.update()
        else:
            loss.backward()
            self.opt.step()
        return j_log, reg.detach()


def train_step(
    model: ReconstructorCNN, opt: torch.optim.Optimizer, b: Batch | TensorBatch, cfg: TrainConfig
) -> tuple[float, float]:
    """One optimiser step of a single process on batch ``b`` on the model's device, in
    ``cfg.precision`` (resolved for that device); returns (J, L1 term). A non-finite loss on
    the CPU returns before the update (the weights stay as they were)."""
    dev = _module_device(model)
    stepper = _Stepper(model, model, opt, cfg, dev, resolve_precision(cfg.precision, dev), Dist())
    j, reg = stepper(_as_tensor_batch(b, dev))
    return float(j), float(reg)


class _GlooSyncBatchNorm(torch.nn.BatchNorm2d):
    """BatchNorm2d whose training statistics are those of the global batch across a CPU (gloo)
    process group: ``torch.nn.SyncBatchNorm`` is CUDA-only. Two autograd-aware all-reduces per
    layer (sum with the count, then the centred sum of squares); running statistics as in
    BatchNorm2d (unbiased variance). Same parameter and buffer names."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce

        c = x.shape[1]
        local_n = x.numel() // c
        xf = x.float()
        s = torch.cat([xf.sum(dim=(0, 2, 3)), xf.new_full((1,), float(local_n))])
        s = all_reduce(s)
        n = s[c]
        mean = s[:c] / n
        d = xf - mean[None, :, None, None]
        var = all_reduce(torch.square(d).sum(dim=(0, 2, 3))) / n
        y = d * torch.rsqrt(var + self.eps)[None, :, None, None]
        y = y * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        with torch.no_grad():
            m = self.momentum if self.momentum is not None else 0.1
            total = float(n)
            self.running_mean.mul_(1 - m).add_(m * mean.detach())
            self.running_var.mul_(1 - m).add_(m * var.detach() * total / max(1.0, total - 1))
            self.num_batches_tracked.add_(1)
        return y.to(x.dtype)


def _sync_batchnorm(model: ReconstructorCNN, device: torch.device) -> ReconstructorCNN:
    """BatchNorm layers that normalise with the global batch's statistics under DDP."""
    if device.type == "cuda":
        return torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    for name, mod in list(model.named_children()):
        if type(mod) is torch.nn.BatchNorm2d:
            new = _GlooSyncBatchNorm(mod.num_features, mod.eps, mod.momentum).to(device)
            new.load_state_dict(mod.state_dict())
            new = new.to(memory_format=torch.channels_last)
            setattr(model, name, new)
    return model


def _log_default(msg: str) -> None:
    tqdm.write(msg)


def _quiet(msg: str) -> None:
    pass


def _choose_residence(
    data: TrainingData, cfg: TrainConfig, device: torch.device, log: Callable[[str], None]
) -> torch.device | None:
    """Where the split is kept: the device, the host, or None (streamed from the store)."""
    need = data.resident_bytes()
    if cfg.in_memory == "off":
        return None
    if device.type == "cuda" and need <= 0.5 * torch.cuda.mem_get_info(device)[0]:
        return device
    avail = available_memory()
    if cfg.in_memory == "on" or avail is None or need <= 0.5 * avail:
        return torch.device("cpu")
    log(
        f"the split needs {need / 2**30:.2f} GiB, more than half the free memory "
        f"({avail / 2**30:.2f} GiB): streaming it from the store in blocks"
    )
    return None


def _stream_batches(
    data: TrainingData, epoch: int, cfg: TrainConfig, device: torch.device, dist: Dist
) -> Iterator[TensorBatch]:
    for b in data.train_batches(epoch, cfg.seed, cfg.batch_size):
        total = b.x.shape[0]
        if dist.active:
            if total < dist.world:
                return
            lo, hi = _share(total, dist.rank, dist.world)
            b = Batch(b.x[lo:hi], b.target[lo:hi], b.c_power[lo:hi])
        tb = _as_tensor_batch(b, device)
        tb.global_size = total
        yield tb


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
    Under ``torchrun`` (``WORLD_SIZE`` > 1) every process trains its share and only rank 0 logs
    and writes files.
    Raises ``NonFiniteLossError`` on a NaN/inf loss, leaving the last checkpoint as it was."""
    if cfg.mode != data.mode:
        raise ValueError(f"training mode {cfg.mode} but the data was prepared for {data.mode}")
    dist = dist_from_env()
    device = resolve_device(cfg.device, dist.local_rank)
    precision = resolve_precision(cfg.precision, device, warn=dist.main)
    if not dist.main:
        log = _quiet
    opened_group = False
    if dist.active:
        import torch.distributed as td

        opened_group = not td.is_initialized()
        init_distributed(dist, device)
    try:
        return _train(
            data, out_dir, cfg, name, resume, overwrite, callback, log, dist, device, precision
        )
    finally:
        if opened_group:
            import torch.distributed as td

            td.destroy_process_group()


def _train(
    data: TrainingData,
    out_dir: str | os.PathLike,
    cfg: TrainConfig,
    name: str | None,
    resume: bool,
    overwrite: bool,
    callback: Callable[[int, int], None] | None,
    log: Callable[[str], None],
    dist: Dist,
    device: torch.device,
    precision: str,
) -> TrainResult:
    paths = RunPaths(Path(out_dir), name or default_name(cfg.mode))
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    data_id = data.identity()
    mvm_id = data.mvm.identity() if (data.mvm is not None and cfg.mode == "cnn+mvm") else None
    if dist.main:
        # Temporary files of a run killed while writing (the real files are intact).
        for stale in paths.out_dir.glob(f".{paths.name}.*.tmp-*"):
            stale.unlink(missing_ok=True)

    module = ReconstructorCNN(data.n, data.num_modes, cfg.head_batchnorm, seed=cfg.seed).to(device)
    if dist.active:
        module = _sync_batchnorm(module, device)
    module.train()
    opt = torch.optim.Adam(module.parameters(), lr=cfg.lr, fused=device.type == "cuda")
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
    start_epoch, best_val, best_epoch, elapsed = 0, math.inf, 0, 0.0
    best_state: dict[str, torch.Tensor] | None = None
    history: list[dict[str, Any]] = []
    baseline: dict[str, Any] = {}

    if paths.checkpoint.exists() and resume:
        ck = load_checkpoint(paths.checkpoint)
        _check_resumable(ck, cfg, data_id, mvm_id)
        module.load_state_dict(ck["model"])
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
    if cfg.init and start_epoch == 0:
        _init_from(module, cfg.init, data, cfg, log)

    model: torch.nn.Module = module
    if dist.active:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(
            module,
            device_ids=[device.index] if device.type == "cuda" else None,
            broadcast_buffers=False,  # synchronised BatchNorm: the buffers agree already
        )
    stepper = _Stepper(model, module, opt, cfg, device, precision, dist)
    compiled = None
    if cfg.compile:
        compiled = torch.compile(model, mode=cfg.compile)

    t_load = time.perf_counter()
    place = _choose_residence(data, cfg, device, log)
    res = ResidentData(data, device, place) if place is not None else None
    t_load = time.perf_counter() - t_load
    where = "streamed from the store" if res is None else f"in {place.type} memory"
    nparam = count_parameters(module)
    log(
        f"{cfg.mode}: {nparam:,} trainable parameters (input 2x{data.n}x{data.n}, "
        f"{data.num_modes} modes, BatchNorm after 1x1 conv: {cfg.head_batchnorm}); "
        f"{data.train_indices.size} train / {data.val_indices.size} val samples {where}"
        f"{f' (read in {t_load:.1f} s)' if res is not None else ''}; device {device}, "
        f"{precision}{f', {dist.world} processes' if dist.active else ''}, "
        f"{torch.get_num_threads()} threads"
    )

    val_bs = cfg.val_batch_size or (1024 if device.type == "cuda" else 64)

    def validate() -> tuple[float, float]:
        if res is not None:
            return evaluate_resident(module, res, cfg.eps, val_bs, dist)
        return evaluate(module, data, data.val_indices, cfg.eps, val_bs)

    if not baseline:
        _, zero = validate()
        baseline = {"zero_val_loss": zero, "mode": cfg.mode}
        what = "MVM alone" if cfg.mode == "cnn+mvm" else "zero output"
        log(f"validation J of {what}: {zero:.5g}")

    nb = data.num_train_batches(cfg.batch_size)
    last_plot = -math.inf
    check_every = 1 if stepper.check else 50
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        lr = opt.param_groups[0]["lr"]
        sum_j = torch.zeros((), dtype=torch.float64, device=device)
        sum_l1 = torch.zeros((), dtype=torch.float64, device=device)
        bad = torch.zeros((), dtype=torch.bool, device=device)
        count = 0
        step_s = 0.0
        first_unchecked = 0
        bar = tqdm(
            total=nb,
            desc=f"epoch {epoch + 1}/{cfg.epochs}",
            unit="batch",
            disable=not cfg.progress or not dist.main,
            leave=False,
            dynamic_ncols=True,
        )

        def fail(i: int, j: Any, reg: Any, first: int, epoch: int = epoch) -> NonFiniteLossError:
            where = f"batch {i + 1}" if check_every == 1 else f"batches {first + 1}-{i + 1}"
            return NonFiniteLossError(
                f"non-finite loss at epoch {epoch + 1}, {where} (J {j}, L1 {reg});"
                " training stopped before the update. The last good checkpoint "
                f"({_ck_desc(paths, epoch)}) is kept. Check the data for NaN/inf, lower "
                "--lr, or train with --precision fp32."
            )

        batches = (
            res.train_batches(epoch, cfg.seed, cfg.batch_size, dist.rank, dist.world)
            if res is not None
            else _stream_batches(data, epoch, cfg, device, dist)
        )
        try:
            for i, b in enumerate(batches):
                ts = time.perf_counter()
                if compiled is not None:  # the first step compiles; a failure trains eagerly
                    stepper.model = compiled
                    compiled = None
                    try:
                        j, reg = stepper(b)
                    except Exception as e:  # noqa: BLE001 - any compiler failure
                        log(f"torch.compile failed ({type(e).__name__}: {e}); training eagerly")
                        stepper.model = model
                        j, reg = stepper(b)
                else:
                    j, reg = stepper(b)
                step_s += time.perf_counter() - ts  # CPU: the step itself (CUDA: its launch)
                g = b.global_size or b.size
                if stepper.check:
                    jf, rf = float(j), float(reg)
                    if not (math.isfinite(jf) and math.isfinite(rf)):
                        raise fail(i, jf, rf, i)
                else:
                    bad |= ~(torch.isfinite(j) & torch.isfinite(reg))
                    if (i + 1) % check_every == 0:
                        if bool(bad):
                            raise fail(i, "nan/inf", "", first_unchecked)
                        first_unchecked = i + 1
                sum_j += j.double() * g
                sum_l1 += reg.double() * g
                count += g
                bar.update(1)
                if i % 10 == 0 and stepper.check:
                    bar.set_postfix(J=f"{float(sum_j) / count:.4g}", refresh=False)
                if callback is not None:
                    callback(epoch, i)
            if not stepper.check and bool(bad):
                raise fail(nb - 1, "nan/inf", "", first_unchecked)
        finally:
            bar.close()
        mean_j, mean_l1 = float(sum_j) / count, float(sum_l1) / count
        train_time = time.perf_counter() - t0
        val, _ = validate()
        if not math.isfinite(val):
            raise NonFiniteLossError(
                f"non-finite validation loss ({val}) after epoch {epoch + 1}; training stopped. "
                f"The last good checkpoint ({_ck_desc(paths, epoch)}) is kept."
            )
        sched.step()
        improved = val < best_val
        if improved:
            best_val, best_epoch = val, epoch + 1
            best_state = {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}
        dt = time.perf_counter() - t0
        elapsed += dt
        history.append(
            {
                "epoch": epoch + 1,
                "train_loss": mean_j,
                "train_l1": mean_l1,
                "val_loss": val,
                "lr": lr,
                "train_s": train_time,
                "step_s": step_s,
                "epoch_s": dt,
                "samples_per_s": count / train_time,
                "device": str(device),
                "precision": precision,
                "processes": dist.world,
                "best": improved,
            }
        )
        if dist.main:
            state = {
                "format": CHECKPOINT_FORMAT,
                "train_config": dataclasses.asdict(cfg),
                "data": data_id,
                "mvm": mvm_id,
                "epoch": epoch + 1,
                "model": {k: v.detach().cpu() for k, v in module.state_dict().items()},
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
            f"epoch {epoch + 1}/{cfg.epochs}: train J {mean_j:.5g} (+L1 "
            f"{mean_l1:.3g}), val J {val:.5g}{' *' if improved else ''}, lr {lr:.3g}, "
            f"{train_time:.1f} s train + {dt - train_time:.1f} s val, "
            f"{count / train_time:,.0f} samples/s"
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
    if cfg.export and dist.main:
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
    if dist.active:
        import torch.distributed as td

        td.barrier()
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
        "precision": h[-1].get("precision") if h else None,
        "device": h[-1].get("device") if h else None,
        "processes": h[-1].get("processes", 1) if h else 1,
        "samples_per_s": round(h[-1].get("samples_per_s", 0.0), 1) if h else None,
        "threads": torch.get_num_threads(),
        "torch": str(torch.__version__),
        "val_loss": [round(x["val_loss"], 6) for x in h],
        "train_loss": [round(x["train_loss"], 6) for x in h],
    }
