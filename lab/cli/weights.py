"""`stereotap weights download|check`: the official CoTracker3 checkpoints, fetched and verified."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

MODEL_FAILED = 1  # the exit code of a model that fails, as on every command


def _line(err: Exception) -> str:
    from lab.cli import one_line  # the package imports this module while it loads

    return one_line(str(err))


weights_app = typer.Typer(help="Fetch and verify the CoTracker3 checkpoints.", no_args_is_help=True)


def _report(checks: list) -> None:
    for c in checks:
        note = "matches the recorded size and sha256" if c.recorded else "no record to compare"
        print(f"ok  {c.path}  {c.kind}  {c.size} bytes  sha256 {c.sha256[:16]}...  ({note})")


@weights_app.command("download")
def download(
    directory: Annotated[
        Path | None,
        typer.Option(
            "--dir",
            help="target folder (default: $STEREOTAP_WEIGHTS_DIR or ~/.cache/stereotap/cotracker3)",
        ),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="download again even if present")] = False,
) -> None:
    """Download scaled_online.pth and scaled_offline.pth, record their size/sha256, load them strictly."""
    from tracking.cotracker3.weights import WeightsError, download_weights

    try:
        _report(download_weights(directory, force=force))
    except WeightsError as err:
        print(f"error: {_line(err)}", file=sys.stderr)
        raise typer.Exit(MODEL_FAILED) from None


@weights_app.command("check")
def check(paths: Annotated[list[Path], typer.Argument(help="checkpoint files to verify")]) -> None:
    """Verify local checkpoint files: size and sha256 against the record, strict load."""
    from tracking.cotracker3.weights import WeightsError, check_weights

    failed = False
    for path in paths:
        try:
            _report([check_weights(path)])
        except WeightsError as err:
            print(f"error: {_line(err)}", file=sys.stderr)
            failed = True
    if failed:
        raise typer.Exit(MODEL_FAILED)


def register(app: typer.Typer) -> None:
    """Add the weights command group."""
    app.add_typer(weights_app, name="weights")
