"""`stereotap calibrate-stereo`: stereo calibration from a folder of left*/right* image pairs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lab.calibration.board import Board
from lab.calibration.stereo import StereoCalibrationResult, calibrate_stereo_images
from lab.cli.bars import progress_bars
from lab.cli.paths import writable_file


def calibrate_stereo(
    images: Annotated[Path, typer.Option("--images", help="folder of left*/right* image pairs")],
    pattern: Annotated[str, typer.Option("--pattern", help="inner corners COLSxROWS, e.g. 9x6")],
    square: Annotated[float, typer.Option("--square", help="square size (mm)")],
    out: Annotated[Path, typer.Option("--out", help="calibration file (.yaml/.yml/.xml/.json)")],
    max_view_rms_px: Annotated[
        float, typer.Option("--max-view-rms", help="reject views above this reprojection RMS (px)")
    ] = 1.0,
) -> None:
    """Calibrate both cameras and the stereo pose; write the calibration and a summary beside it."""
    board = Board.parse(pattern, square)
    writable_file(out)
    with progress_bars(transient=True) as bars:
        update = bars("detecting")
        result = calibrate_stereo_images(
            images, board, max_view_rms_px=max_view_rms_px, progress=lambda i, n: update(i, n, "")
        )
    summary = result.save(out)
    print_stereo_result(result, f"{out} ({summary.name})")


def print_stereo_result(result: StereoCalibrationResult, written: str) -> None:
    """The rejected views and the figures of a stereo calibration written to `written`."""
    for view in result.views:
        if not view.used:
            print(f"rejected {view.name}: {view.reason}")
    cal = result.calibration
    print(
        f"{result.n_used}/{len(result.views)} views, RMS {cal.rms_px:.4f} px, "
        f"baseline {cal.baseline_mm:.4f} mm -> {written}"
    )


def register(app: typer.Typer) -> None:
    """Add the calibrate-stereo command."""
    app.command("calibrate-stereo")(calibrate_stereo)
