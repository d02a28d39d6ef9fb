"""The nlwfs command line: one-line errors with exit status 2, --version (issue #27, item 11)."""

from __future__ import annotations

import nlwfs
import pytest
from nlwfs.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"nlwfs {nlwfs.__version__}"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["simulate", "--frames", "0"], "expected a positive integer, got 0"),
        (["simulate", "--levels", "0"], "expected a positive integer, got 0"),
        (["simulate", "--seed", "99999999999999999999999"], "seed must be in [0, 2**63)"),
        (["simulate", "--seed", "-1"], "seed must be in [0, 2**63)"),
    ],
)
def test_bad_numbers_are_one_line_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_os_errors_are_one_line_errors(tmp_path, capsys):
    """A store that cannot be written (here: its folder is a file) is a message, exit 2."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    argv = ["dataset", "generate", "--preset", "quick", "--samples", "8"]
    rc = main([*argv, "--out", str(blocker / "d.zarr"), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("nlwfs: error:") and err.count("\n") == 1
