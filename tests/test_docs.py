"""Committed evidence stays current: a report under ``docs/`` made by an older minor version of
nlwfs than the package fails here, so stale numbers cannot linger (regenerate the report with
``nlwfs reproduce`` and copy it in)."""

from __future__ import annotations

import re
from pathlib import Path

import nlwfs
import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
REPORTS = sorted(DOCS.glob("*-run/report.md"))


def _minor(version: str) -> tuple[int, int]:
    m = re.match(r"(\d+)\.(\d+)", version)
    assert m, version
    return int(m.group(1)), int(m.group(2))


def report_version(text: str) -> str:
    """The nlwfs version in a report's machine row (``... nlwfs X.Y.Z |``)."""
    m = re.search(r"^\| machine \|.*\bnlwfs (\d+\.\d+\.\d+\S*) \|", text, re.M)
    if m is None:
        raise ValueError("no '| machine | ... nlwfs X.Y.Z |' row")
    return m.group(1)


def test_report_version_is_read() -> None:
    row = "| machine | AMD EPYC, 2 cores; Python 3.11.7; nlwfs 0.5.2 |"
    assert report_version(f"# r\n\n{row}\n") == "0.5.2"
    with pytest.raises(ValueError):
        report_version("| machine | no version here |")


def test_the_quick_run_report_is_committed() -> None:
    assert DOCS / "quick-run" / "report.md" in REPORTS


@pytest.mark.parametrize("report", REPORTS, ids=lambda p: p.parent.name)
def test_committed_reports_are_from_this_minor_version(report: Path) -> None:
    made_by = report_version(report.read_text())
    assert _minor(made_by) >= _minor(nlwfs.__version__), (
        f"{report.relative_to(DOCS.parent)} was made by nlwfs {made_by}, the package is "
        f"{nlwfs.__version__}: regenerate it (nlwfs reproduce) from the code as it is"
    )
