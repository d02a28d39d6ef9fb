#!/usr/bin/env python
"""Coverage-guided fuzzing of the dataset metadata reader (issue #27) with atheris (libFuzzer for
Python; ``pip install atheris``).

    python fuzz/python/dataset_meta.py [libFuzzer flags, e.g. -runs=1000000 -max_total_time=60]

Every input is written as the root ``zarr.json`` of a real, complete tiny store (on /dev/shm when
it exists) and the store is opened with ``nlwfs.dataset.open``, then its metadata, config and
split are read. A damaged root must give a readable store or a ``ValueError`` (which
``json.JSONDecodeError`` is) naming the problem: any other exception, a crash or a hang is a
finding (libFuzzer writes the input to ``fuzz/artifacts/dataset_meta/crash-*``; ``-timeout``
bounds one execution, 10 s by default here). The seed is the root of that very store (made afresh
each run: its ``store_token`` must match the store's completion markers), kept next to the store;
new inputs go to ``fuzz/corpus/dataset_meta/`` (ignored).
"""

from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import atheris

with atheris.instrument_imports():
    import nlwfs
    from nlwfs import dataset as D

TINY = dict(pupil_pixels=32, output_pixels=8, actuators_across=4, filter_halfwidth_lod=8)
HERE = Path(__file__).resolve().parent.parent


def _store() -> tuple[Path, bytes]:
    base = "/dev/shm" if os.path.isdir("/dev/shm") else None
    root = Path(tempfile.mkdtemp(prefix="nlwfs-fuzz-", dir=base))
    path = root / "d.zarr"
    cfg = nlwfs.Config.preset("quick", **TINY)
    D.generate(cfg, 40, path, seed=3, chunk_size=16, progress=False)
    return path, (path / "zarr.json").read_bytes()


PATH, GOOD = _store()
ROOT = PATH / "zarr.json"
atexit.register(shutil.rmtree, PATH.parent, ignore_errors=True)


def one_input(data: bytes) -> None:
    ROOT.write_bytes(data)
    try:
        ds = D.open(PATH, allow_incomplete=bool(data[:1] == b" "))
        # What a reader then uses: the config, the split and the sizes.
        _ = (ds.config, len(ds), ds.train_indices, ds.val_indices, ds.metadata)
    except ValueError:
        pass


def main() -> None:
    seeds = PATH.parent / "seeds"
    seeds.mkdir()
    (seeds / "zarr.json").write_bytes(GOOD)
    corpus = HERE / "corpus" / "dataset_meta"
    corpus.mkdir(parents=True, exist_ok=True)
    args = [sys.argv[0], *sys.argv[1:]]
    if not any(a.startswith("-timeout") for a in args):
        args.append("-timeout=10")
    if not any(a.startswith("-artifact_prefix") for a in args):
        (HERE / "artifacts" / "dataset_meta").mkdir(parents=True, exist_ok=True)
        args.append(f"-artifact_prefix={HERE / 'artifacts' / 'dataset_meta'}/")
    if not any(not a.startswith("-") for a in args[1:]):
        args += [str(corpus), str(seeds)]
    atheris.Setup(args, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
