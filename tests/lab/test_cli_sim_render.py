"""`stereotap sim-render` shows its progress and never writes into an earlier render."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path

import pytest

import lab.cli.sim as sim_cli
from lab.cli import main


def test_a_folder_with_an_earlier_render_is_refused(cli_error, tmp_path: Path) -> None:
    out = tmp_path / "frames"
    out.mkdir()
    (out / "left_000.png").write_bytes(b"old")
    (out / "right_000.png").write_bytes(b"old")
    (out / "notes.txt").write_text("mine")
    code, err = cli_error("sim-render", "--out", str(out), "--frames", "1")
    assert code == 2 and err == (
        f"error: {out}: already holds 2 files of an earlier render (left_*, right_*, "
        "stereo.yaml); choose a new --out or empty it (nothing is overwritten)"
    )
    assert (out / "left_000.png").read_bytes() == b"old"
    assert sorted(p.name for p in out.iterdir()) == ["left_000.png", "notes.txt", "right_000.png"]


def test_the_render_shows_its_progress_and_a_folder_of_other_files_is_used(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    seen: list[tuple[str, int, int]] = []

    @contextmanager
    def bars(transient: bool = False):
        def factory(name: str):
            return lambda done, total, _label: seen.append((name, done, total))

        yield factory

    monkeypatch.setattr(sim_cli, "progress_bars", bars)
    out = tmp_path / "frames"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    monkeypatch.setattr(sys, "argv", ["stereotap", "sim-render", "--out", str(out),
                                      "--frames", "2", "--phantom", "checkerboard"])  # fmt: skip
    with pytest.raises(SystemExit) as done:
        main()
    assert done.value.code == 0, capsys.readouterr().err
    assert seen and seen[-1] == ("pairs rendered", 2, 2)
    assert all(total == 2 and 0 <= n <= 2 for _, n, total in seen)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["left_000.png", "left_001.png", "notes.txt", "right_000.png",
                     "right_001.png", "stereo.yaml"]  # fmt: skip


def test_a_render_that_fails_is_one_error_line(cli_error, tmp_path: Path, monkeypatch) -> None:
    def broken(*_args, **_kw):
        raise OSError(28, "No space left on device", str(tmp_path / "f" / "left_000.png"))

    monkeypatch.setattr(sim_cli, "render_simulated_pairs", broken)
    code, err = cli_error("sim-render", "--out", str(tmp_path / "f"))
    assert code == 2 and err == f"error: {tmp_path / 'f' / 'left_000.png'}: no space left on device"
