"""benchmarks/train_throughput.py runs in its CI size and writes a readable JSON."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "train_throughput.py"


def test_train_throughput_quick(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("train_throughput", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    argv = ["--quick", "--networks", "quick", "--steps", "3", "--warmup", "1", "--threads", "1"]
    assert mod.main([*argv, "--device", "cpu", "--out", str(tmp_path)]) == 0
    (path,) = tmp_path.glob("train_throughput_*_cpu_*.json")
    doc = json.loads(path.read_text())
    (run,) = doc["runs"]
    assert doc["quick"] and doc["machine"]["device"] == "cpu"
    assert run["network"] == "quick" and run["modes"] == 216 and run["precision"] == "fp32"
    assert run["batches"] == 50 and run["train_samples"] == 3200
    # the epoch contains its steps: the ratio is >= 1, and the share outside them in [0, 1)
    assert run["epoch_over_pure"] >= 1.0 and 0.0 <= run["outside_step_share"] < 1.0
    assert run["samples_per_s"] > 0 and run["pure_samples_per_s"] > 0
    assert "epoch/pure" in capsys.readouterr().out
