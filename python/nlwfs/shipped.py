"""Shipped models: a folder of exported CNN / CNN+MVM models with a manifest.

A models folder (e.g. ``models/paper/``) holds exported safetensors models (the format of
``nlwfs_train.export``, int8 calibration included), each with its training history
(``NAME.history.json``), and ``manifest.json``::

    {"format": "nlwfs-models/1", "nlwfs_version": "0.6.0", "preset": "paper", "created": ...,
     "models": [{"file": "b1_cnn_mvm.safetensors", "sha256": ..., "bytes": ..., "beta": "1",
                 "mode": "cnn+mvm", "config_hash": ..., "mvm_matrix_sha256": ...,
                 "dataset": {...}, "training": {...}, "trained_on": "...", "history": ...}]}

:func:`pack` writes such a folder from exported models; :func:`load_manifest` reads and
verifies one (every file present with its SHA-256); :func:`check_entry` tells whether an entry
fits a run: the same config hash and, for CNN+MVM, the same MVM matrix (SHA-256 of its C-order
float32 bytes, as the export records it). ``nlwfs reproduce --models DIR`` uses the entries that
fit instead of training them, and refuses, naming the difference, any entry that does not.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FORMAT",
    "ShippedModelError",
    "check_entry",
    "find_entry",
    "load_manifest",
    "matrix_sha256",
    "model_metadata",
    "pack",
]

#: Manifest format tag.
FORMAT = "nlwfs-models/1"
_MAX_HEADER = 100 * 2**20


class ShippedModelError(ValueError):
    """A shipped model that does not fit the run asking for it (config, MVM, file damaged)."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def matrix_sha256(matrix: Any) -> str:
    """SHA-256 of the C-order little-endian float32 bytes of a matrix (the identity an exported
    CNN+MVM model records of its MVM, ``metadata["mvm"]["matrix_sha256"]``)."""
    a = np.ascontiguousarray(np.asarray(matrix), dtype="<f4")
    return hashlib.sha256(a.tobytes()).hexdigest()


def model_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The metadata of an exported model (safetensors header), JSON entries decoded.
    ``FileNotFoundError`` if missing, ``ValueError`` if it is not an nlwfs export."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file {path} does not exist")
    with open(path, "rb") as f:
        raw = f.read(8)
        if len(raw) != 8:
            raise ValueError(f"{path}: not a safetensors file (too short)")
        n = int.from_bytes(raw, "little")
        if not 0 < n <= _MAX_HEADER:
            raise ValueError(f"{path}: not a safetensors file (header length {n})")
        try:
            header = json.loads(f.read(n))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: unreadable safetensors header ({e})") from None
    meta = dict(header.get("__metadata__") or {})
    if not str(meta.get("format", "")).startswith("nlwfs-cnn/"):
        raise ValueError(f"{path}: not an nlwfs model export (format {meta.get('format')!r})")
    out: dict[str, Any] = {}
    for k, v in meta.items():
        try:
            out[k] = json.loads(v) if isinstance(v, str) and v[:1] in "{[n" else v
        except json.JSONDecodeError:
            out[k] = v
    return out


def _beta_label(beta: float) -> str:
    from fractions import Fraction

    return str(Fraction(float(beta)).limit_denominator(12))


def pack(
    models: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    preset: str | None = None,
    trained_on: str | None = None,
    notes: str = "",
) -> dict[str, Any]:
    """Copy exported ``models`` (and each one's ``NAME.history.json`` when present) into the
    folder ``out`` and write its ``manifest.json`` (entries of models already listed there under
    the same file name are replaced, the others kept). ``trained_on``: the hardware that trained
    them (default: this machine's CPU and the device the history records). Returns the
    manifest."""
    from . import __version__
    from .config import Config
    from .cpu import machine_info

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    man_path = out / "manifest.json"
    manifest: dict[str, Any] = {"format": FORMAT, "models": []}
    if man_path.exists():
        manifest = _read_manifest(man_path)
    entries = {e["file"]: e for e in manifest.get("models", [])}
    cpu = machine_info().get("cpu", "unknown CPU")
    for src in models:
        src = Path(src)
        meta = model_metadata(src)
        cfg = Config.from_json(json.dumps(meta["config"]))
        if cfg.hash() != meta["config_hash"]:
            raise ValueError(f"{src}: its config does not hash to its config_hash")
        mvm = meta.get("mvm") if isinstance(meta.get("mvm"), dict) else None
        if meta["mode"] == "cnn+mvm" and mvm is None:
            raise ValueError(f"{src}: a cnn+mvm export without its MVM identity")
        dst = out / src.name
        if src.resolve() != dst.resolve():
            _copy_atomic(src, dst)
        hist_src = src.with_suffix("").with_suffix(".history.json")
        hist = None
        if hist_src.is_file():
            hist = dst.with_suffix("").with_suffix(".history.json").name
            if hist_src.resolve() != (out / hist).resolve():
                _copy_atomic(hist_src, out / hist)
        tr = meta.get("training") or {}
        entries[dst.name] = {
            "file": dst.name,
            "sha256": _sha256(dst),
            "bytes": dst.stat().st_size,
            "beta": _beta_label(cfg.beta),
            "mode": meta["mode"],
            "config_name": cfg.name,
            "config_hash": meta["config_hash"],
            "mvm_matrix_sha256": None if mvm is None else mvm.get("matrix_sha256"),
            "mvm_config_hash": None if mvm is None else mvm.get("config_hash"),
            "dataset": meta.get("dataset"),
            "eps": meta.get("eps"),
            "epochs": tr.get("epochs"),
            "best_epoch": tr.get("best_epoch"),
            "best_val_J": tr.get("best_val_loss"),
            "baseline_J": tr.get("zero_cnn_val_loss"),
            "train_time_s": tr.get("train_time_s"),
            "precision": tr.get("precision"),
            "device": tr.get("device"),
            "trained_on": trained_on or f"{cpu}; {tr.get('device', '?')}",
            "training": tr,
            "history": hist,
        }
    manifest.update(
        {
            "format": FORMAT,
            "nlwfs_version": __version__,
            "preset": preset if preset is not None else manifest.get("preset"),
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "notes": notes or manifest.get("notes", ""),
            "models": sorted(entries.values(), key=lambda e: e["file"]),
        }
    )
    tmp = man_path.with_name(f".{man_path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, man_path)
    return manifest


def _copy_atomic(src: Path, dst: Path) -> None:
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)


def _read_manifest(path: Path) -> dict[str, Any]:
    try:
        m = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: unreadable manifest ({e})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise ValueError(f"{path}: not an nlwfs models manifest (format {FORMAT!r} expected)")
    if not isinstance(m.get("models"), list):
        raise ValueError(f"{path}: manifest without a 'models' list")
    for e in m["models"]:
        if not isinstance(e, dict) or not {"file", "sha256", "beta", "mode", "config_hash"} <= set(
            e
        ):
            raise ValueError(f"{path}: malformed model entry {e!r}")
    return m


def load_manifest(folder: str | os.PathLike[str], verify: bool = True) -> dict[str, Any]:
    """The manifest of a models folder, with ``"folder"`` set; with ``verify`` every listed file
    must exist with its recorded SHA-256 (``ShippedModelError`` names the first that does
    not). ``FileNotFoundError`` when the folder or its manifest is missing."""
    folder = Path(folder)
    path = folder / "manifest.json"
    if not folder.is_dir():
        raise FileNotFoundError(f"models folder {folder} does not exist")
    if not path.is_file():
        raise FileNotFoundError(
            f"{folder} has no manifest.json (write one with `nlwfs models pack`)"
        )
    m = _read_manifest(path)
    if verify:
        for e in m["models"]:
            f = folder / e["file"]
            if Path(e["file"]).name != e["file"]:
                raise ShippedModelError(f"{path}: entry file {e['file']!r} is not a plain name")
            if not f.is_file():
                raise ShippedModelError(f"{path} lists {e['file']}, which is missing")
            sha = _sha256(f)
            if sha != e["sha256"]:
                raise ShippedModelError(
                    f"{f}: SHA-256 {sha[:12]}... differs from the manifest's {e['sha256'][:12]}... "
                    "(damaged or replaced; re-pack or fetch the folder again)"
                )
    m["folder"] = str(folder)
    return m


def find_entry(manifest: dict[str, Any], beta: float | str, mode: str) -> dict[str, Any] | None:
    """The manifest's entry for ``(beta, mode)``, or None."""
    label = beta if isinstance(beta, str) else _beta_label(beta)
    hits = [e for e in manifest["models"] if e["beta"] == label and e["mode"] == mode]
    if len(hits) > 1:
        raise ShippedModelError(
            f"{manifest.get('folder', 'manifest')}: {len(hits)} models for beta {label} {mode}"
        )
    return hits[0] if hits else None


def check_entry(
    entry: dict[str, Any], config_hash: str, mvm_matrix: Any | None = None, what: str = "run"
) -> None:
    """Raise :class:`ShippedModelError` unless ``entry`` was trained for the config with hash
    ``config_hash`` and, for CNN+MVM, on top of the MVM whose matrix is ``mvm_matrix`` (an
    array, or its :func:`matrix_sha256`)."""
    name = entry["file"]
    if entry["config_hash"] != config_hash:
        raise ShippedModelError(
            f"shipped model {name} was trained for config {entry['config_hash']}, the {what} "
            f"uses {config_hash} (another preset or override): train it instead, or pass "
            "a models folder made for this config"
        )
    if entry["mode"] == "cnn+mvm":
        if mvm_matrix is None:
            raise ShippedModelError(f"shipped model {name} is a cnn+mvm: its MVM is needed")
        sha = mvm_matrix if isinstance(mvm_matrix, str) else matrix_sha256(mvm_matrix)
        if entry.get("mvm_matrix_sha256") != sha:
            raise ShippedModelError(
                f"shipped model {name} was trained on top of the MVM with matrix SHA-256 "
                f"{str(entry.get('mvm_matrix_sha256'))[:12]}..., the {what}'s MVM has "
                f"{sha[:12]}... (another calibration seed, n_val or alpha): its correction "
                "would not fit this MVM"
            )


# -- command line -------------------------------------------------------------------------------
def _cmd_pack(args: Any) -> int:
    m = pack(
        args.model, args.out, preset=args.preset, trained_on=args.trained_on, notes=args.notes or ""
    )
    print(f"{args.out}/manifest.json: {len(m['models'])} model(s)")
    return _cmd_list_manifest(load_manifest(args.out))


def _cmd_list(args: Any) -> int:
    return _cmd_list_manifest(load_manifest(args.folder, verify=not args.no_verify))


def _cmd_list_manifest(m: dict[str, Any]) -> int:
    print(
        f"{m['folder']}: preset {m.get('preset')}, packed by nlwfs {m.get('nlwfs_version')} "
        f"({m.get('created')}); files verified against their SHA-256"
    )
    print(
        f"{'file':<28} {'beta':>5} {'mode':<8} {'epochs':>6} {'val J':>8} {'base J':>8}  trained on"
    )
    for e in m["models"]:
        vj = e.get("best_val_J")
        bj = e.get("baseline_J")
        print(
            f"{e['file']:<28} {e['beta']:>5} {e['mode']:<8} {e.get('epochs') or '-':>6} "
            f"{'-' if vj is None else f'{vj:.4f}':>8} {'-' if bj is None else f'{bj:.4f}':>8}  "
            f"{e.get('trained_on')}"
        )
    return 0


def add_cli(subparsers: Any, *_: Any) -> None:
    """``nlwfs models pack | list``."""
    s = subparsers.add_parser("models", help="shipped models: pack exports into a folder, list one")
    sub = s.add_subparsers(dest="models_command", required=True)
    p = sub.add_parser("pack", help="copy exported models into a folder and write its manifest")
    p.add_argument("model", nargs="+", help="exported .safetensors models (nlwfs_train)")
    p.add_argument("--out", required=True, help="models folder (e.g. models/paper)")
    p.add_argument("--preset", help="the preset they were trained for (recorded)")
    p.add_argument("--trained-on", help="hardware that trained them (default: this machine)")
    p.add_argument("--notes", help="free text recorded in the manifest")
    p.set_defaults(func=_cmd_pack)
    p = sub.add_parser("list", help="verify a models folder and list its models")
    p.add_argument("folder")
    p.add_argument("--no-verify", action="store_true", help="skip the SHA-256 check")
    p.set_defaults(func=_cmd_list)
