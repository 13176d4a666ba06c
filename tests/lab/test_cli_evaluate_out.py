"""`stereotap evaluate` checks its output folder first but creates it only when it has results."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

import lab.cli.evaluate as evaluate_cli
from lab.cli import main


def _evaluate(monkeypatch: pytest.MonkeyPatch, capsys, *args: str) -> tuple[int, str]:
    monkeypatch.setattr(sys, "argv", ["stereotap", "evaluate", *args])
    with pytest.raises(SystemExit) as exit_info:
        main()
    return exit_info.value.code, capsys.readouterr().err.strip()


def test_a_refused_evaluation_leaves_no_output_folder(monkeypatch, capsys, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    runs.mkdir()
    out = tmp_path / "new" / "evaluation"
    code, err = _evaluate(monkeypatch, capsys, str(runs), "--out", str(out))
    assert code == 2 and "no camera_to_robot.json next to the runs" in err
    assert not (tmp_path / "new").exists()


def test_an_unwritable_output_is_refused_before_any_run_is_read(
    monkeypatch, capsys, tmp_path: Path
) -> None:
    def no_evaluation(*_args, **_kw):
        raise AssertionError("the runs must not be read")

    monkeypatch.setattr(evaluate_cli, "load_and_evaluate", no_evaluation)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    code, err = _evaluate(monkeypatch, capsys, str(tmp_path), "--out", str(blocker / "evaluation"))
    assert code == 2 and "a-file is not a folder" in err
    code, err = _evaluate(monkeypatch, capsys, str(tmp_path), "--out", str(blocker))
    assert code == 2 and "exists and is not a folder" in err
