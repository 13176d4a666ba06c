"""The `stereotap` command line: one sub-command module per area, registered here."""

from __future__ import annotations

import importlib
import logging
import sys

import typer

from protocol.errors import ConfigError

app = typer.Typer(
    name="stereotap",
    help="Markerless 3D tissue tracking in stereo endoscopy, with the robot rig that tests it.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Each module defines `register(app: typer.Typer) -> None`.
COMMAND_MODULES: tuple[str, ...] = (
    "lab.cli.calibration",
    "lab.cli.evaluate",
    "lab.cli.tracking",
    "lab.cli.recording",
    "lab.cli.sim",
    "lab.cli.experiment",
    "lab.cli.weights",
)


@app.callback()
def _root(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="log at DEBUG level"),
) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app)


def main() -> None:
    """Entry point: run the app and turn known errors into one clear line and a non-zero exit."""
    try:
        app()
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
