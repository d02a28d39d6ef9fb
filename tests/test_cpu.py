"""nlwfs.cpu_features(): what was detected, which tier runs, and NLWFS_ISA."""

import os
import subprocess
import sys

import nlwfs
import numpy as np
import pytest

TIERS = ["portable", "avx2", "avx512", "avx512vnni", "amx"]


def test_cpu_features_reports_a_consistent_selection():
    d = nlwfs.cpu_features()
    assert d["tier"] in TIERS and d["best"] in TIERS
    assert TIERS.index(d["tier"]) <= TIERS.index(d["best"])
    if d["requested"] is None:
        assert d["tier"] == d["best"]
    else:
        want = min(TIERS.index(d["requested"]), TIERS.index(d["best"]))
        assert d["tier"] == TIERS[want]
    f = d["features"]
    assert isinstance(f["avx2"], bool) and isinstance(f["fma"], bool)
    # AVX2 + FMA is the floor of every vector tier.
    if d["best"] != "portable":
        assert f["avx2"] and f["fma"]
    comps = d["components"]
    assert len(comps) >= 10
    for name, tier in comps.items():
        assert TIERS.index(tier) <= TIERS.index(d["tier"]), name
    assert isinstance(d["cpu"], str) and d["cpu"]


def _run(code: str, isa: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, NLWFS_ISA=isa)
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )


def test_unknown_tier_is_a_value_error_at_import():
    r = _run("import nlwfs", "avx3")
    assert r.returncode != 0
    assert "ValueError" in r.stderr and "NLWFS_ISA" in r.stderr and "portable" in r.stderr


def test_forced_portable_tier_gives_the_same_sensor_bits():
    code = (
        "import sys, numpy as np, nlwfs\n"
        "cfg = nlwfs.Config.preset('quick')\n"
        "sim = nlwfs.Simulator(cfg)\n"
        "c = np.random.default_rng(0).normal(0, 0.2, sim.num_actuators)\n"
        "s = sim.measure(c, photons=1e5, seed=3)\n"
        "print(nlwfs.cpu_features()['tier'])\n"
        "sys.stdout.write(s.astype(np.float32).tobytes().hex())\n"
    )
    out = {}
    for isa in ["portable", ""]:
        r = _run(code, isa)
        assert r.returncode == 0, r.stderr
        tier, data = r.stdout.split("\n", 1)
        out[isa] = (tier, np.frombuffer(bytes.fromhex(data), dtype=np.float32))
    assert out["portable"][0] == "portable"
    if out[""][0] == "portable":
        pytest.skip("this CPU has no vector tier")
    assert np.array_equal(out["portable"][1], out[""][1])
