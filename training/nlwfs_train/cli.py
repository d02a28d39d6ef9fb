"""``nlwfs train`` / ``python -m nlwfs_train``: train the CNN or CNN+MVM reconstructor.

Example::

    nlwfs train --data data/quick.zarr --mode cnn+mvm --mvm mvm.safetensors --out models/

trains on a CUDA GPU when there is one (``--device``), in bf16 where the hardware has it
(``--precision auto``), and writes
``models/cnn_mvm.{ckpt.pt,history.json,curves.png,safetensors,onnx}``. A killed run continues
with ``--resume``. Exit status: 0 done, 2 bad input, 3 NaN/inf loss (the last good checkpoint is
kept), 130 interrupted.

Several GPUs or nodes: ``torchrun --nproc_per_node N -m nlwfs_train ...`` (DistributedDataParallel;
``--batch-size`` is the global batch, split across the processes).

This module imports torch only inside ``main`` so that ``--help`` and the nlwfs CLI stay fast.
"""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["add_arguments", "add_cli", "build_parser", "main", "run_args"]

DESCRIPTION = (
    "Train the Landman & Haffert 2020 CNN (mode cnn) or the CNN on top of an MVM (mode "
    "cnn+mvm) on an nlwfs dataset, then export it (safetensors with BatchNorm folded and int8 "
    "calibration, plus ONNX)."
)


def build_parser(prog: str = "nlwfs train") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=DESCRIPTION)
    add_arguments(p)
    return p


def add_cli(subparsers: argparse._SubParsersAction, *_unused: object) -> None:
    """Register ``train`` on the nlwfs command line's subparsers (imports no torch).
    ``args.func(args)`` then runs it and returns the exit status."""
    s = subparsers.add_parser(
        "train", help="train the CNN / CNN+MVM reconstructor (PyTorch)", description=DESCRIPTION
    )
    add_arguments(s)
    s.set_defaults(func=lambda args: run_args(args, prog="nlwfs train"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset store (nlwfs dataset)")
    p.add_argument("--mode", choices=("cnn", "cnn+mvm"), default="cnn+mvm")
    p.add_argument("--mvm", help="MVM file (mode cnn+mvm): nlwfs.Mvm, .npz, .safetensors, .npy")
    p.add_argument("--mvm-config-hash", help="config hash of a bare .npy MVM")
    p.add_argument("--out", default="models", help="output folder (default: models)")
    p.add_argument("--name", help="file stem in --out (default: cnn / cnn_mvm)")
    p.add_argument(
        "--epochs",
        type=int,
        help="total epochs (default by preset: paper 100, quick 20; others 100)",
    )
    p.add_argument(
        "--lr-step",
        type=int,
        help="multiply the learning rate by --lr-gamma (0.5) every N epochs "
        "(default by preset: paper 20, quick 5)",
    )
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (1e-3)")
    p.add_argument("--lr-gamma", type=float, default=0.5)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--l1", type=float, default=1e-6, help="L1 strength on fc weights (1e-6)")
    p.add_argument("--eps", type=float, default=0.01, help="loss epsilon (0.01)")
    p.add_argument("--seed", type=int, default=0, help="init and shuffling seed (0)")
    p.add_argument(
        "--device",
        default="auto",
        help="auto | cpu | cuda | cuda:N (default auto: CUDA when torch sees a GPU, else CPU; "
        "under torchrun cuda means cuda:LOCAL_RANK)",
    )
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16", "fp16"),
        help="training autocast (default auto: bf16 on CUDA and on CPUs with bf16 units, AMX / "
        "AVX-512-BF16; fp32 elsewhere; fp16 with a gradient scaler, CUDA only)",
    )
    p.add_argument("--bf16", action="store_true", help="same as --precision bf16")
    p.add_argument(
        "--in-memory",
        choices=("auto", "on", "off"),
        default="auto",
        help="read the split once into memory, on the GPU when it fits (default auto: when it "
        "fits in half the free memory; off: stream blocks from the store every epoch)",
    )
    p.add_argument(
        "--compile",
        nargs="?",
        const="default",
        default="",
        choices=("default", "reduce-overhead", "max-autotune"),
        help="torch.compile the model (mode default; reduce-overhead adds CUDA graphs); "
        "falls back to eager where compiling fails",
    )
    p.add_argument(
        "--head-batchnorm",
        action="store_true",
        help="BatchNorm after the 1x1 conv too (3,512,316 parameters at paper size)",
    )
    p.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    p.add_argument(
        "--init",
        default="",
        metavar="CKPT",
        help="start from the best weights of this checkpoint (<name>.ckpt.pt), e.g. to retrain a "
        "model on frames recorded in its own closed loop (nlwfs dataset record)",
    )
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument("--overwrite", action="store_true", help="discard an existing checkpoint")
    p.add_argument("--export-only", action="store_true", help="export the checkpoint's best")
    p.add_argument("--no-onnx", action="store_true", help="skip the ONNX export")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--block-mib", type=int, default=256, help="read block size (MiB)")
    p.add_argument("--calibration-samples", type=int, default=2048)
    p.add_argument("--calibration-percentile", type=float, default=99.99)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .data import TrainingData, open_dataset
    from .export import export_checkpoint
    from .mvm import load_mvm
    from .train import RunPaths, TrainConfig, default_name, default_schedule, train

    dataset = open_dataset(args.data)
    mvm = None
    if args.mvm:
        mvm = load_mvm(args.mvm, config_hash=args.mvm_config_hash)
    elif args.mode == "cnn+mvm":
        raise ValueError("mode cnn+mvm needs --mvm (or use --mode cnn)")
    data = TrainingData(dataset, args.mode, mvm, block_bytes=args.block_mib << 20)
    epochs, lr_step = default_schedule(getattr(data.config, "name", None))
    cfg = TrainConfig(
        mode=args.mode,
        epochs=args.epochs if args.epochs is not None else epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        lr_step_epochs=args.lr_step if args.lr_step is not None else lr_step,
        lr_gamma=args.lr_gamma,
        l1=args.l1,
        eps=args.eps,
        seed=args.seed,
        precision=_precision(args),
        device=args.device,
        in_memory=args.in_memory,
        compile=args.compile,
        head_batchnorm=args.head_batchnorm,
        threads=args.threads,
        progress=not args.no_progress,
        block_bytes=args.block_mib << 20,
        onnx=not args.no_onnx,
        calibration_samples=args.calibration_samples,
        calibration_percentile=args.calibration_percentile,
        init=args.init,
    )
    paths = RunPaths(Path(args.out), args.name or default_name(args.mode))
    if args.export_only:
        if not paths.checkpoint.exists():
            raise FileNotFoundError(f"no checkpoint {paths.checkpoint} to export")
        export_checkpoint(
            paths.checkpoint,
            data,
            paths.model,
            onnx_path=None if args.no_onnx else paths.onnx,
            calibration_samples=args.calibration_samples,
            calibration_percentile=args.calibration_percentile,
            log=print,
        )
        return 0
    res = train(data, args.out, cfg, name=paths.name, resume=args.resume, overwrite=args.overwrite)
    if os.environ.get("RANK", "0") != "0":  # torchrun: rank 0 reports
        return 0
    print(
        f"done: {res.epochs} epochs, best validation J {res.best_val_loss:.5g} at epoch "
        f"{res.best_epoch} ({res.baseline['zero_val_loss']:.5g} for "
        f"{'MVM alone' if args.mode == 'cnn+mvm' else 'zero output'}), "
        f"{res.elapsed_s / 60:.1f} min; model {paths.model}"
    )
    return 0


def _precision(args: argparse.Namespace) -> str:
    if args.bf16 and args.precision not in (None, "bf16"):
        raise ValueError(f"--bf16 contradicts --precision {args.precision}")
    return "bf16" if args.bf16 else (args.precision or "auto")


def _passive_openmp() -> None:
    """Sleeping (not spinning) OpenMP workers: on a shared CPU, spinning threads that wait for a
    descheduled peer made 2-thread steps ~9x slower (893 vs 98 ms). Only effective before torch
    is first imported; an explicit OMP_WAIT_POLICY wins."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def main(argv: list[str] | None = None, prog: str = "nlwfs train") -> int:
    """``nlwfs train ARGS``: parse ``argv`` (default ``sys.argv[1:]``), run, return the status."""
    return run_args(build_parser(prog).parse_args(argv), prog)


def run_args(args: argparse.Namespace, prog: str = "nlwfs train") -> int:
    """Run parsed arguments; errors become a message on stderr and the exit status."""
    _passive_openmp()
    try:
        import torch  # noqa: F401
    except ImportError as e:
        print(
            f"{prog}: error: PyTorch is not installed ({e}); install the training package: "
            "pip install -e training",
            file=sys.stderr,
        )
        return 2
    from .train import NonFiniteLossError

    try:
        return _run(args)
    except NonFiniteLossError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 3
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"{prog}: interrupted; the last completed epoch is checkpointed in {args.out}: "
            "rerun with --resume to continue",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
