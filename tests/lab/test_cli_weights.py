"""`stereotap weights check`: good files pass, missing or damaged ones fail naming the file."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lab.cli import app

FIXTURE = (
    Path(__file__).resolve().parents[2]
    / ".."
    / "shared"
    / "fixtures"
    / "cotracker3"
    / "online_state_fp16.pt"
)


def test_missing_file_names_it_and_how_to_get_it(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["weights", "check", str(tmp_path / "scaled_online.pth")])
    assert result.exit_code == 1  # a model that fails, as on every command
    assert "scaled_online.pth" in result.output and "stereotap weights download" in result.output


@pytest.mark.skipif(
    not FIXTURE.exists(), reason="../shared/fixtures/cotracker3 is not beside the checkout"
)
def test_a_loadable_checkpoint_passes_and_a_truncated_one_fails(tmp_path: Path) -> None:
    good = tmp_path / "scaled_online.pth"
    shutil.copy(FIXTURE, good)
    result = CliRunner().invoke(app, ["weights", "check", str(good)])
    assert result.exit_code == 0, result.output
    assert "online" in result.output
    bad = tmp_path / "scaled_offline.pth"
    bad.write_bytes(FIXTURE.read_bytes()[: 1 << 20])
    result = CliRunner().invoke(app, ["weights", "check", str(good), str(bad)])
    assert result.exit_code == 1
    assert "scaled_offline.pth" in result.output
