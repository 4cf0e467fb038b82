"""The distribution's metadata: one version, the license, floors the CI step can pin, the import names."""

from __future__ import annotations

import runpy
import tomllib
from importlib import metadata
from pathlib import Path

import roilqr_dist

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_the_version_is_written_once():
    assert PYPROJECT["project"]["dynamic"] == ["version"]
    assert "version" not in PYPROJECT["project"]
    assert PYPROJECT["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "roilqr_dist.__version__"}
    assert metadata.version("roilqr-dist") == roilqr_dist.__version__


def test_the_license_file_matches_the_declared_license():
    assert PYPROJECT["project"]["license"] == "MIT"
    assert PYPROJECT["project"]["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License\n")
    assert "Copyright (c) 2026 The roilqr-dist developers" in text
    assert 'THE SOFTWARE IS PROVIDED "AS IS"' in text


def test_every_requirement_has_a_floor_the_ci_step_pins():
    floors = runpy.run_path(str(ROOT / ".ci" / "floors.py"))["floors"](ROOT / "pyproject.toml")
    project = PYPROJECT["project"]
    names = {r.split(">=")[0].strip() for r in project["dependencies"]}
    names |= {r.split(">=")[0].strip() for extra in project["optional-dependencies"].values() for r in extra}
    assert set(floors) == names
    assert {"ray[default]", "numpy", "scipy", "pyarrow", "numba", "matplotlib", "pytest", "ruff"} <= set(floors)


def test_the_test_extra_holds_what_the_tests_import_and_dev_the_tools():
    extras = PYPROJECT["project"]["optional-dependencies"]
    test = {r.split(">=")[0].split("[")[0] for r in extras["test"]}
    # pytest-xdist is not imported: `pytest -n 2` runs the suite on 2 processes with it.
    assert {"pytest", "pytest-xdist", "matplotlib", "jsonschema", "pyyaml", "moto"} == test
    readme = (ROOT / "README.md").read_text()
    assert ".venv/bin/python -m pytest -q -n 2\n" in readme
    assert [r.split(">=")[0] for r in extras["dev"]] == ["ruff"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "pip install -e '.[test]'" in ci and "pip install -e '.[dev]'" in ci and ".ci/floors" in ci
    assert "\n.venv/bin/python -m pytest -q -n 2 || tests=$?\n" in ci  # exactly the README's test command


def test_the_wheel_installs_the_three_import_packages():
    assert PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"] == ["roilqr_dist*", "workers*", "driver*"]
    readme = (ROOT / "README.md").read_text()
    assert "`roilqr_dist`" in readme and "`workers`" in readme and "`driver`" in readme
