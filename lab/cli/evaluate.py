"""`stereotap evaluate`: results.csv and report.md from run folders."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from lab.cli.paths import creatable_dir, writable_dir
from lab.cli.recording import calibrations_named_by
from lab.evaluation.batch import load_and_evaluate
from lab.evaluation.latency import latency_source
from lab.evaluation.loader import find_camera_to_robot, find_run_dirs
from lab.evaluation.results import write_results_csv
from lab.report.markdown import write_report
from protocol.calibration import CameraToRobot
from protocol.errors import ConfigError


def _named_calibration(dirs: list[Path]) -> Path:
    """The camera_to_robot.json the runs in `dirs` were recorded with (named in their
    manifests), where there is no --calibration and none next to the runs; refused where they
    name none, several, or one that is gone."""
    named = calibrations_named_by(find_run_dirs(dirs))
    if len(named) > 1:
        raise ConfigError(
            f"the runs were recorded with different calibrations ({', '.join(map(str, named))}); "
            "evaluate each session apart, or pass --calibration"
        )
    if not named:
        raise ConfigError(
            "no camera_to_robot.json next to the runs or named in their manifests; pass "
            "--calibration"
        )
    if not named[0].is_file():
        raise ConfigError(
            f"{named[0]}: the calibration the runs were recorded with is gone (none is next to "
            "the runs); pass --calibration"
        )
    print(f"calibration: {named[0]} (the one the runs were recorded with)")
    return named[0]


def evaluate(
    dirs: Annotated[list[Path], typer.Argument(help="run folders, or folders that contain them")],
    out: Annotated[Path, typer.Option("--out", help="where results.csv and report.md go")] = Path(
        "evaluation"
    ),
    calibration: Annotated[
        Path | None,
        typer.Option(
            "--calibration",
            help="camera_to_robot.json (default: the one next to the runs, else the one their "
            "manifests name)",
        ),
    ] = None,
    latency_s: Annotated[
        float | None,
        typer.Option(
            "--latency-s",
            help="video-to-robot latency to apply (s); default: estimated from the tracked "
            "motion (median over the runs), as `stereotap run` does",
        ),
    ] = None,
    include_incomplete: Annotated[
        bool, typer.Option("--include-incomplete", help="also evaluate runs that did not finish")
    ] = False,
) -> None:
    """Measure tracked against robot paths; write results.csv, report.md and figures."""
    if latency_s is not None and not (math.isfinite(latency_s) and abs(latency_s) <= 5.0):
        raise ConfigError(f"--latency-s {latency_s}: must be a finite number of seconds, |s| <= 5")
    for d in dirs:
        if not d.is_dir():
            raise ConfigError(f"{d}: {'no such folder' if not d.exists() else 'not a folder'}")
    creatable_dir(out)  # created only once there are results to write
    cal_path = calibration or find_camera_to_robot(dirs) or _named_calibration(dirs)
    cam_to_robot = CameraToRobot.load(cal_path)
    done = load_and_evaluate(dirs, cam_to_robot, latency_s, include_incomplete)
    for s in done.skipped:
        print(f"warning: skipped {s}")
    if not done.results:
        raise ConfigError("no run could be evaluated (see the skipped runs above)")
    write_results_csv(done.results, writable_dir(out) / "results.csv")
    source = latency_source(done.latency_runs)
    report = write_report(done.results, out, [cam_to_robot], done.skipped, latency_source=source)
    applied = f"latency {done.latency_s * 1e3:.1f} ms"
    print(
        f"{len(done.results)} runs evaluated ({applied}, {source}) -> {out / 'results.csv'}, {report}"
    )


def register(app: typer.Typer) -> None:
    """Add the evaluate command."""
    app.command("evaluate")(evaluate)
