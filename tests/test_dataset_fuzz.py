"""The dataset metadata reader under random damage (issue #27, fuzzing of the metadata reader):
1,000 seeded mutations of a real store's ``zarr.json`` metadata (entries deleted, retyped,
replaced by huge, negative, NaN or nested values, the JSON truncated) must each give a readable
store or a ``ValueError`` naming the problem: never another exception type, and never a hang
(``num_chunks = 10**9`` once scanned for hours)."""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import nlwfs
import numpy as np
import pytest
from nlwfs import dataset as D

TINY = dict(pupil_pixels=32, output_pixels=8, actuators_across=4, filter_halfwidth_lod=8)
CASES = int(os.environ.get("NLWFS_FUZZ_CASES", "1000"))

_VALUES = [
    None,
    True,
    0,
    -1,
    1,
    2**63,
    10**9,
    1.5,
    float("nan"),
    float("inf"),
    "",
    "x",
    "0",
    [],
    [1, 2],
    {},
    {"a": 1},
]


def _mutate(meta: dict, rng: np.random.Generator) -> dict:
    m = json.loads(json.dumps(meta))
    for _ in range(int(rng.integers(1, 4))):
        keys = list(m)
        k = keys[int(rng.integers(len(keys)))]
        op = int(rng.integers(5))
        if op == 0:
            del m[k]
        elif op == 1:
            m[k] = _VALUES[int(rng.integers(len(_VALUES)))]
        elif op == 2 and isinstance(m[k], int | float) and not isinstance(m[k], bool):
            m[k] = m[k] * int(rng.choice([-1, 2, 1000, 10**6])) + int(rng.integers(-2, 3))
        elif op == 3 and isinstance(m[k], str) and m[k]:
            s = m[k]
            i = int(rng.integers(len(s)))
            m[k] = s[:i] + chr(int(rng.integers(32, 127))) + s[i + 1 :]
        else:
            m[str(rng.integers(1000))] = _VALUES[int(rng.integers(len(_VALUES)))]
    return m


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = nlwfs.Config.preset("quick", **TINY)
    p = tmp_path_factory.mktemp("fz") / "s.zarr"
    D.generate(cfg, 96, p, seed=2, chunk_size=32, workers=1, progress=False)
    return p


def test_damaged_metadata_is_a_value_error_or_a_good_store(store: Path, tmp_path: Path) -> None:
    root = json.loads((store / "zarr.json").read_text())
    meta = root["attributes"][D._ATTR]
    rng = np.random.default_rng(int(os.environ.get("NLWFS_FUZZ_SEED", "20261222")))
    work = tmp_path / "w.zarr"
    shutil.copytree(store, work)
    outcomes = {"ok": 0, "ValueError": 0}
    slowest = 0.0
    for case in range(CASES):
        if case % 50 == 49:  # now and then a truncated or non-JSON root document
            text = json.dumps(root)[: int(rng.integers(1, 200))]
        else:
            r = json.loads(json.dumps(root))
            r["attributes"][D._ATTR] = _mutate(meta, rng)
            text = json.dumps(r)
        (work / "zarr.json").write_text(text)
        t0 = time.perf_counter()
        try:
            ds = D.open(work, allow_incomplete=True)
            len(ds)
            outcomes["ok"] += 1
        except ValueError:
            outcomes["ValueError"] += 1
        except Exception as e:  # noqa: BLE001 - the point of the test
            pytest.fail(f"case {case}: {type(e).__name__}: {e}\nmetadata: {text[:2000]}")
        slowest = max(slowest, time.perf_counter() - t0)
    assert outcomes["ValueError"] > CASES // 4 and slowest < 2.0, (outcomes, slowest)


@pytest.mark.parametrize("attributes", [None, [], "x", 3])
def test_root_attributes_that_are_not_an_object(tmp_path, attributes):
    """Found by the coverage-guided fuzzer (fuzz/python/dataset_meta.py, in CI): a root
    zarr.json whose "attributes" is null raised AttributeError instead of a ValueError."""
    path = tmp_path / "d.zarr"
    D.generate(nlwfs.Config.preset("quick", **TINY), 20, path, chunk_size=16, progress=False)
    doc = json.loads((path / "zarr.json").read_text())
    doc["attributes"] = attributes
    (path / "zarr.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="not an nlwfs dataset"):
        D.open(path)
