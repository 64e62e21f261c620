"""The workspace's test configuration: `colcon test` and the root pytest run the same tests
the same way (pure, no ROS)."""

from __future__ import annotations

import ast
import configparser
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("tvc_common", "tvc_plant_sim", "tvc_controller", "tvc_estimator")
SHARED_OPTIONS = ("timeout", "addopts", "filterwarnings", "markers")


def _ini(path: Path) -> dict:
    parser = configparser.ConfigParser(interpolation=None)
    assert parser.read(path), f"{path}: missing"
    return {k: " ".join(v.split()) for k, v in parser["pytest"].items()}


def _setup_keywords(path: Path) -> dict:
    tree = ast.parse(path.read_text())
    call = next(n for n in ast.walk(tree)
                if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup")
    out = {}
    for kw in call.keywords:
        try:
            out[kw.arg] = ast.literal_eval(kw.value)
        except ValueError:
            out[kw.arg] = None            # computed (package_name, glob): not checked here
    return out


@pytest.mark.parametrize("package", PACKAGES)
def test_package_pytest_config_is_the_roots(package):
    """Same markers, timeout, warnings filter and options whichever way the tests run."""
    root, pkg = _ini(ROOT / "pytest.ini"), _ini(ROOT / "src" / package / "pytest.ini")
    assert {k: pkg.get(k) for k in SHARED_OPTIONS} == {k: root.get(k) for k in SHARED_OPTIONS}
    assert pkg["testpaths"] == "test"
    assert f"src/{package}/test" in root["testpaths"].split()


@pytest.mark.parametrize("package", PACKAGES)
def test_colcon_runs_pytest_on_each_package(package):
    """colcon's pytest step runs for a package whose setup.py lists pytest as a test extra
    (colcon_core.task.python.test.has_test_dependency); package.xml says the same to rosdep."""
    setup = _setup_keywords(ROOT / "src" / package / "setup.py")
    test_extra = setup["extras_require"]["test"]
    assert "pytest" in test_extra and "pytest-timeout" in test_extra
    depends = {e.text for e in ET.parse(ROOT / "src" / package / "package.xml").getroot()
               .iter("test_depend")}
    assert {"python3-pytest", "python3-pytest-timeout"} <= depends
    tests = sorted((ROOT / "src" / package / "test").glob("test_*.py"))
    assert tests, f"{package} has no tests"


def test_test_modules_have_unique_names():
    """The root run imports every test module by its base name (no __init__.py)."""
    names = [p.name for p in ROOT.glob("src/*/test/test_*.py")] + \
        [p.name for p in (ROOT / "test").glob("test_*.py")]
    assert len(names) == len(set(names)), sorted(n for n in names if names.count(n) > 1)
