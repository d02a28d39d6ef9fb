"""Requests too large for memory raise MemoryError naming their size (issue #27 item 1): a
failed allocation inside the Rust core aborts the interpreter (SIGABRT), so the Python front
estimates what a call allocates first."""

from __future__ import annotations

import nlwfs
import numpy as np
import pytest
from nlwfs import _memory

QUICK = nlwfs.Config.preset("quick")


def _needs_less_than(nbytes: float) -> None:
    avail = _memory.available_bytes()
    if avail is None or avail >= nbytes:
        pytest.skip(f"this machine has {avail} bytes available: the request would fit")


def test_available_memory_is_read() -> None:
    avail = _memory.available_bytes()
    assert avail is None or 2**20 < avail < 2**50


def test_a_huge_batch_is_refused_before_the_core() -> None:
    sim = nlwfs.Simulator(QUICK)
    b = 12_200_000  # 100 GB of output (the reported reproduction aborted with exit 134)
    _needs_less_than(b * 2 * QUICK.output_pixels**2 * 4)
    coeffs = np.zeros((b, sim.num_actuators), np.float32)  # untouched pages: not resident
    with pytest.raises(MemoryError, match=r"measure_batch of 12200000 frames needs about"):
        sim.measure_batch(coeffs)


def test_a_huge_closed_loop_and_calibration_are_refused() -> None:
    mvm = nlwfs.Mvm.calibrate(nlwfs.Simulator(QUICK), n_val=64)
    _needs_less_than(10**12 * 48)
    with pytest.raises(MemoryError, match="closed_loop of 1 x 1000000000000"):
        nlwfs.closed_loop(QUICK.replace(iterations=10**12), mvm, runs=1, progress=False)
    paper = nlwfs.Simulator(nlwfs.Config.preset("paper"))
    _needs_less_than(8 * 2 * 10**6 * paper.num_measurements)
    with pytest.raises(MemoryError, match="Mvm.calibrate needs about"):
        nlwfs.Mvm.calibrate(paper, n_val=10**6)


def test_the_estimate_uses_the_memory_available_now(monkeypatch) -> None:
    monkeypatch.setattr(_memory, "available_bytes", lambda: 10 * 2**20)
    with pytest.raises(MemoryError, match=r"a Simulator of 8192 px pupil, 8192 px images needs"):
        nlwfs.Simulator(QUICK.replace(pupil_pixels=8192, output_pixels=8192))
    nlwfs.Simulator(QUICK)  # 128 / 32 px: about 1.2 MB
    monkeypatch.setattr(_memory, "available_bytes", lambda: None)  # unknown: nothing refused
    nlwfs.Simulator(QUICK)
