"""The estimator package's layers import one way, and nothing imports inside a function but
optional dependencies (the architecture section of the README states both)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "tvc_estimator"

#: subpackage -> the subpackages it may import (README, Architecture: the one-way flow)
ALLOWED = {
    "recording": set(),
    "model": set(),
    "experiments": {"recording", "model"},
    "diagnosis": {"recording", "model", "experiments"},
    "ros": {"recording", "model", "experiments", "diagnosis"},
    "apps": {"recording", "model", "experiments", "diagnosis", "ros"},
}
#: what may be imported inside a function: optional or platform-dependent modules only
OPTIONAL = {"matplotlib", "lz4", "compression", "backports", "zstandard"}


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py"))


def _layer(path: Path) -> str:
    parts = path.relative_to(PACKAGE).parts
    return parts[0] if len(parts) > 1 else "(top)"


def imports_across_layers(path: Path):
    """(line, imported module) for every import of another estimator subpackage."""
    own = _layer(path)
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and \
                node.module.startswith("tvc_estimator."):
            target = node.module.split(".")[1]
            if target != own:
                yield node.lineno, target


def local_imports(path: Path):
    for fn in ast.walk(ast.parse(path.read_text())):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    yield node.lineno, node.names[0].name
                elif isinstance(node, ast.ImportFrom):
                    yield node.lineno, node.module or ""


def test_every_module_is_in_a_layer():
    assert {_layer(p) for p in _modules()} == set(ALLOWED) | {"(top)"}
    assert [p.name for p in _modules() if _layer(p) == "(top)"] == ["__init__.py"]


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_imports_run_one_way(layer):
    bad = [f"{p.relative_to(PACKAGE)}:{line} imports {target}"
           for p in _modules() if _layer(p) == layer
           for line, target in imports_across_layers(p) if target not in ALLOWED[layer]]
    assert not bad, bad


def test_no_function_local_imports_but_optional_ones():
    bad = [f"{p.relative_to(PACKAGE)}:{line} {name}" for p in _modules()
           for line, name in local_imports(p) if name.split(".")[0] not in OPTIONAL]
    assert not bad, bad


def test_the_checks_see_a_violation(tmp_path):
    """Negative control: a model module importing the diagnosis, inside a function."""
    bad = tmp_path / "model" / "x.py"
    bad.parent.mkdir()
    bad.write_text("def f():\n    from tvc_estimator.diagnosis.fit import fit\n")
    global PACKAGE
    saved, PACKAGE = PACKAGE, tmp_path
    try:
        assert list(imports_across_layers(bad)) == [(2, "diagnosis")]
        assert "diagnosis" not in ALLOWED["model"]
        assert list(local_imports(bad)) == [(2, "tvc_estimator.diagnosis.fit")]
    finally:
        PACKAGE = saved
