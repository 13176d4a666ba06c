"""The dependency direction of DESIGN.md, checked with import-linter's contracts in pyproject.toml,
and the tests importing the checkout's own packages."""

from __future__ import annotations

import importlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_hold() -> None:
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    if not Path(exe).exists():
        pytest.fail("lint-imports (import-linter) is not installed: pip install -e '.[dev]'")
    result = subprocess.run([exe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.parametrize("package", ["protocol", "tracking", "drivers", "mocks", "lab"])
def test_the_tests_import_this_checkouts_packages(package: str) -> None:
    # a test folder that is a package of the same name (tests/lab/__init__.py) shadowed `lab`:
    # its submodules then came from wherever the venv's editable install pointed
    module = importlib.import_module(package)
    assert module.__file__ is not None
    assert Path(module.__file__).resolve() == ROOT / package / "__init__.py"
