"""Going on with an interrupted session: which planned runs are done, and setting aside the rest.

A session folder's `runs/` holds one folder per run of the plan. On resume, a run whose recording
closed complete, with the same run spec, requested backend and stereo calibration as planned now,
is kept and not run again. Runs that ended aborted or never closed (the process died) are moved,
whole, to `superseded/<run_id>-<n>` and run again; nothing is deleted. Anything that does not
belong to this plan, or a run still being written, stops the resume before any motion.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from lab.recording import RunReader
from protocol.errors import ConfigError
from protocol.plan import RunSpec

log = logging.getLogger(__name__)

SUPERSEDED = "superseded"


@dataclass(frozen=True)
class ResumeState:
    """What a resume keeps and what it runs again."""

    done: dict[str, RunReader]  # run_id -> the complete recording kept
    redo: list[Path]  # run folders to set aside before their runs are repeated


def resume_state(
    runs_dir: Path, specs: Sequence[RunSpec], backend: str, calibration: dict[str, object]
) -> ResumeState:
    """Check `runs_dir` against the plan's runs; raises ConfigError naming the first mismatch."""
    planned = {spec.run_id: spec for spec in specs}
    done: dict[str, RunReader] = {}
    redo: list[Path] = []
    if not runs_dir.is_dir():
        return ResumeState(done, redo)
    for run_dir in sorted(runs_dir.iterdir()):
        spec = planned.get(run_dir.name)
        if spec is None or not run_dir.is_dir():
            raise ConfigError(f"{run_dir}: not a run of this plan; cannot resume into this folder")
        try:
            reader = RunReader(run_dir)
        except ConfigError:  # died before its manifest was written
            redo.append(run_dir)
            continue
        status = reader.status
        if status == "recording":
            raise ConfigError(
                f"{run_dir}: still being recorded by process {reader.manifest.writer_pid}"
            )
        if status != "complete":
            redo.append(run_dir)
            continue
        notes = reader.manifest.notes
        if notes.get("run_spec") != spec.model_dump(mode="json"):
            raise ConfigError(
                f"{run_dir}: recorded with another run spec than the plan gives now "
                "(plan, seed or camera-to-robot calibration changed); start a new --out folder"
            )
        if notes.get("backend_requested") != backend:
            raise ConfigError(
                f"{run_dir}: recorded with backend {notes.get('backend_requested')!r}, "
                f"not {backend!r}; resume with --backend {notes.get('backend_requested')}"
            )
        if reader.manifest.calibration != calibration:
            raise ConfigError(
                f"{run_dir}: recorded with another stereo calibration than the rig's now"
            )
        done[spec.run_id] = reader
    return ResumeState(done, redo)


def set_aside(run_dirs: Sequence[Path], session_dir: Path) -> list[Path]:
    """Move each run folder to `session_dir/superseded/<run_id>-<n>` (n: the first free number)."""
    target_dir = session_dir / SUPERSEDED
    moved = []
    for run_dir in run_dirs:
        target_dir.mkdir(exist_ok=True)
        n = 1
        while (target := target_dir / f"{run_dir.name}-{n}").exists():
            n += 1
        run_dir.rename(target)
        log.info("resume: %s set aside as %s, to be run again", run_dir.name, target)
        moved.append(target)
    return moved
