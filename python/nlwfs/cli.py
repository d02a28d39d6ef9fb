"""Command line: ``nlwfs presets | simulate | dataset ... | train ... | reproduce | models``."""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from .config import PRESETS, Config


def _config_from_args(args: argparse.Namespace) -> Config:
    overrides = {}
    for item in getattr(args, "set", None) or []:
        if "=" not in item:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            overrides[k] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k] = v
    return Config.preset(args.preset, **overrides)


def _add_config_args(p: argparse.ArgumentParser, default: str = "quick") -> None:
    p.add_argument("--preset", default=default, choices=sorted(PRESETS), help="config preset")
    p.add_argument(
        "--set",
        action="append",
        metavar="FIELD=VALUE",
        help="override a config field (repeatable), e.g. --set beta=1 --set photons=1e4",
    )


def cmd_presets(args: argparse.Namespace) -> int:
    for name, p in PRESETS.items():
        c = Config.preset(name)
        print(f"{name}: {p['description']}")
        print(
            f"    pupil {c.pupil_pixels} px, images {c.output_pixels} px, "
            f"{c.actuators_across} actuators across, beta {c.beta:.3g}, photons {c.photons:g}, "
            f"hash {c.hash()}"
        )
        try:
            from .reproduce import PLANS, describe_plan
        except ImportError:  # pragma: no cover - a partial install
            continue
        if name in PLANS:
            for line in describe_plan(name):
                print(line)
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from .simulator import Simulator

    cfg = _config_from_args(args)
    sim = Simulator(cfg)
    print(sim)
    rng = np.random.default_rng(args.seed)
    rms = np.geomspace(0.01, 2.0, args.levels)
    frames = args.frames
    print(f"{'input RMS (rad)':>16} {'signal RMS':>11} {'noise RMS':>10}   ({frames} frames each)")
    t0 = time.perf_counter()
    for k, r in enumerate(rms):
        c = rng.normal(0.0, r, (frames, sim.num_actuators))
        clean = sim.to_vector(sim.measure_batch(c))
        noisy = sim.to_vector(sim.measure_batch(c, photons=cfg.photons, seed=args.seed + k))
        sig = np.sqrt((clean**2).mean())
        noise = np.sqrt(((noisy - clean) ** 2).mean())
        print(f"{r:16.3f} {sig:11.4f} {noise:10.4f}")
    dt = time.perf_counter() - t0
    n = 2 * frames * len(rms)
    print(f"{n} frames in {dt:.2f} s ({1e3 * dt / n:.2f} ms per frame, all cores)")
    return 0


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= v < 2**63:
        raise argparse.ArgumentTypeError(f"seed must be in [0, 2**63), got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(prog="nlwfs", description=__doc__)
    p.add_argument("--version", action="version", version=f"nlwfs {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("presets", help="list the configuration presets")
    s.set_defaults(func=cmd_presets)

    s = sub.add_parser("simulate", help="a short simulation: sensor response vs input RMS")
    _add_config_args(s)
    s.add_argument("--frames", type=_positive_int, default=32)
    s.add_argument("--levels", type=_positive_int, default=8)
    s.add_argument("--seed", type=_seed, default=0)
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser(
        "train",
        help="train the CNN / CNN+MVM reconstructor (PyTorch; see training/README.md)",
        add_help=False,
    )

    # Subcommands provided by other modules register themselves here.
    for mod in ("dataset", "reproduce", "shipped"):
        try:
            m = __import__(f"nlwfs.{mod}", fromlist=["add_cli"])
        except ImportError:
            continue
        if hasattr(m, "add_cli"):
            m.add_cli(sub, _add_config_args, _config_from_args)
    return p


def _train(argv: list[str]) -> int:
    try:
        from nlwfs_train.cli import main as train_main  # imports no torch
    except ImportError as e:
        print(
            "nlwfs: error: `nlwfs train` needs the training package and PyTorch: "
            "pip install -r training/requirements.txt && pip install --no-deps -e training "
            f"({e})",
            file=sys.stderr,
        )
        return 2
    return int(train_main(argv, prog="nlwfs train") or 0)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["train"]:
        return _train(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, OverflowError, OSError) as e:  # OSError: also a full or read-only disk
        print(f"nlwfs: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("nlwfs: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
