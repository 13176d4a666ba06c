"""`stereotap sim-render`: write a few simulated stereo pairs and the scope's calibration to look at."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lab.cli.bars import progress_bars
from lab.cli.paths import creatable_dir
from lab.mock_rig import render_simulated_pairs
from protocol.errors import ConfigError

FPS = 30.0


def _earlier_render(out: Path) -> list[Path]:
    """What an earlier render left in `out`: its frames and its stereo.yaml."""
    if not out.is_dir():
        return []
    return sorted([*out.glob("left_*"), *out.glob("right_*"), *out.glob("stereo.yaml")])


def _render_with_progress(
    out: Path, phantom: str, frames: int, blur: bool, speed_mm_s: float, seed: int
) -> None:
    """Render with a progress bar of the pairs written."""
    with progress_bars(transient=True) as bars:
        tick = bars("pairs rendered")
        render_simulated_pairs(
            out, phantom, frames, blur, speed_mm_s, seed, FPS, on_pair=lambda n: tick(n, frames, "")
        )


def sim_render(
    out: Annotated[Path, typer.Option("--out", help="folder for left_NNN.png / right_NNN.png")],
    phantom: Annotated[
        str, typer.Option("--phantom", help="tissue, print3d or checkerboard")
    ] = "tissue",
    frames: Annotated[int, typer.Option("--frames", min=1, max=1000)] = 4,
    blur: Annotated[
        bool, typer.Option("--blur/--no-blur", help="integrate motion over the exposure")
    ] = True,
    speed_mm_s: Annotated[
        float, typer.Option("--speed-mm-s", min=0.0, help="0 keeps the phantom still")
    ] = 50.0,
    seed: Annotated[int, typer.Option("--seed")] = 0,
) -> None:
    """Render frames at 30 FPS along a random XYZ trajectory around the home pose (about 1 s a
    pair); a folder holding an earlier render's frames or stereo.yaml is refused."""
    if phantom not in ("tissue", "print3d", "checkerboard"):
        raise typer.BadParameter("must be tissue, print3d or checkerboard", param_hint="--phantom")
    creatable_dir(out)
    earlier = _earlier_render(out)
    if earlier:
        raise ConfigError(
            f"{out}: already holds {len(earlier)} files of an earlier render (left_*, right_*, "
            "stereo.yaml); choose a new --out or empty it (nothing is overwritten)"
        )
    _render_with_progress(out, phantom, frames, blur, speed_mm_s, seed)
    print(f"wrote {frames} {phantom} pairs and stereo.yaml to {out}")


def register(app: typer.Typer) -> None:
    """Add `sim-render` to the app."""
    app.command("sim-render")(sim_render)
