"""The core's layering (issue #24): data flows one way, config -> simulator -> frame ->
reconstructor -> commands -> loop, and no module of `crates/core/src` refers to a module of a
higher layer (`crate::X` paths and `use crate::X` lines, outside comments and test modules).
The layers are stated here, once; docs/architecture.md explains them."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[1] / "crates" / "core" / "src"

#: Bottom to top. A module may use its own layer's and lower layers' modules only.
LAYERS: list[set[str]] = [
    {"error", "cpu"},  # errors; CPU features and tier selection
    {"kernels", "strip_fft", "grid", "config", "noise", "strehl"},  # numerics, the config
    {"dm", "odwfs", "atmosphere", "frame"},  # optics, turbulence, the measurement frame
    {"simulator"},  # DM + sensor + noise -> frames
    {"cnn"},  # the CNN forward passes
    {"mvm"},  # interaction matrix, Tikhonov MVM, its appliers
    {"reconstructor"},  # the real-time reconstructor (CNN, CNN+MVM, MVM)
    {"closed_loop"},  # the loop and its recorder
]


def _layer(mod: str) -> int:
    for i, layer in enumerate(LAYERS):
        if mod in layer:
            return i
    raise AssertionError(f"core module {mod!r} has no layer in tests/test_layering.py")


def _code(text: str) -> str:
    """The source without `//` comments and without `#[cfg(test)] mod ...` blocks' bodies (they
    may use anything)."""
    m = re.search(r"#\[cfg\(test\)\]\s*mod \w+\s*\{", text)  # inline test modules close a file
    if m:
        text = text[: m.start()]
    return "\n".join(line.split("//", 1)[0] for line in text.splitlines())


def _references() -> dict[str, set[str]]:
    refs: dict[str, set[str]] = {}
    for f in sorted(CORE.rglob("*.rs")):
        rel = f.relative_to(CORE)
        mod = rel.parts[0].removesuffix(".rs")
        if mod in ("lib", "main"):
            continue
        if any("test" in p for p in rel.parts[1:]):  # split-out test files (cnn/tests.rs ...)
            continue
        names = set(re.findall(r"\bcrate::([a-z_][a-z0-9_]*)", _code(f.read_text())))
        refs.setdefault(mod, set()).update(names - {mod})
    return refs


def test_every_core_module_has_a_layer():
    mods = {p.stem for p in CORE.glob("*.rs")} - {"lib"}
    mods |= {p.name for p in CORE.iterdir() if p.is_dir()}
    for m in sorted(mods):
        _layer(m)


@pytest.mark.parametrize("mod", sorted(_references()))
def test_no_core_module_uses_a_higher_layer(mod):
    own = _layer(mod)
    bad = sorted(d for d in _references()[mod] if d[0].islower() and _layer(d) > own)
    assert not bad, f"{mod} (layer {own}) uses {bad} from a higher layer"


def test_the_check_sees_a_violation(tmp_path, monkeypatch):
    """The check itself can fail: a frame module that named the loop would be caught."""
    fake = tmp_path / "src"
    fake.mkdir()
    (fake / "frame.rs").write_text("use crate::closed_loop::LoopRunner; // a violation\n")
    (fake / "closed_loop.rs").write_text("use crate::frame::LoopInput;\n")
    monkeypatch.setattr(__import__(__name__), "CORE", fake)
    refs = _references()
    assert refs["frame"] == {"closed_loop"} and _layer("closed_loop") > _layer("frame")


# -- the Python package ------------------------------------------------------------------------
PKG = Path(__file__).resolve().parents[1] / "python" / "nlwfs"

#: Bottom to top, as the core: a module may import its own layer's and lower layers' modules
#: only (imports inside functions included). `from . import __version__` (the package root) is
#: allowed everywhere.
PY_LAYERS: list[set[str]] = [
    {"_native", "_io", "_args", "_memory"},  # the extension; writes; argument and memory checks
    {"config", "cpu"},  # configs and presets; CPU features, the machine's stamp
    {"simulator"},
    {"mvm"},
    {"reconstructor"},
    {"closed_loop"},
    {"dataset"},  # training sets, also from recorded closed loops
    {"fitting"},
    {"shipped"},
    {"reproduce", "report"},  # the paper pipeline and its report (they call each other)
    {"cli", "__main__"},
]


def _py_layer(mod: str) -> int:
    for i, layer in enumerate(PY_LAYERS):
        if mod in layer:
            return i
    raise AssertionError(f"python module nlwfs.{mod} has no layer in tests/test_layering.py")


def _py_imports(text: str) -> set[str]:
    """The nlwfs modules a source imports: `from .X import`, `from . import X, Y`,
    `from nlwfs.X import`, `import nlwfs.X`, `from nlwfs import X` (comments skipped)."""
    code = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    mods = set(re.findall(r"^\s*from\s+(?:\.|nlwfs\.)([a-z_]+)\s+import", code, re.M))
    mods |= set(re.findall(r"^\s*import\s+nlwfs\.([a-z_]+)", code, re.M))
    lists = re.findall(r"^\s*from\s+(?:\.|nlwfs)\s+import\s+\(([^)]*)\)", code, re.M)
    lists += re.findall(
        r"^\s*from\s+(?:\.|nlwfs)\s+import\s+([a-zA-Z_][a-zA-Z_0-9, ]*)$", code, re.M
    )
    for names in lists:
        mods |= {n.strip().split(" as ")[0] for n in names.split(",") if n.strip()}
    return {m for m in mods if (PKG / f"{m}.py").exists() or m == "_native"}


def _py_modules() -> dict[str, set[str]]:
    return {
        f.stem: _py_imports(f.read_text()) - {f.stem}
        for f in sorted(PKG.glob("*.py"))
        if f.stem != "__init__"
    }


@pytest.mark.parametrize("mod", sorted(_py_modules()))
def test_no_python_module_imports_a_higher_layer(mod):
    own = _py_layer(mod)
    bad = sorted(d for d in _py_modules()[mod] if _py_layer(d) > own)
    assert not bad, f"nlwfs.{mod} (layer {own}) imports {bad} from a higher layer"


def test_the_python_check_sees_a_violation():
    src = (
        "from . import _native\n\nclass A:\n    pass\n"
        "def f():\n    from .report import machine_info\n    from . import dataset, shipped\n"
        "    from . import (\n        fitting,\n        mvm as m,\n    )\n"
    )
    assert _py_imports(src) == {"_native", "report", "dataset", "shipped", "fitting", "mvm"}
    assert _py_layer("report") > _py_layer("shipped")
