"""`stereotap sim-render`: write a few simulated stereo pairs and the scope's calibration to look at."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import cv2
import typer

from mocks.world import StereoWorld, WorldConfig
from protocol.pose import Pose
from protocol.trajectory import TrajectorySpec, generate_trajectory

FPS = 30.0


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
    """Render frames at 30 FPS along a random XYZ trajectory around the home pose."""
    if phantom not in ("tissue", "print3d", "checkerboard"):
        raise typer.BadParameter("must be tissue, print3d or checkerboard", param_hint="--phantom")
    world = StereoWorld(WorldConfig(phantom=phantom, seed=seed, blur=blur))  # type: ignore[arg-type]
    home = world.home_pose.position
    if speed_mm_s > 0:
        spec = TrajectorySpec(
            stage="xyz", speed_mm_s=speed_mm_s, duration_s=frames / FPS + 1.0, seed=seed
        )
        path = generate_trajectory(spec)

        def pose_at(t: float) -> Pose:
            return world.home_pose.with_position(home + path.position_at(max(t, 0.0)))
    else:

        def pose_at(t: float) -> Pose:
            return world.home_pose

    out.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        left, right = world.render(pose_at, 0.5 + i / FPS)
        cv2.imwrite(str(out / f"left_{i:03d}.png"), left)
        cv2.imwrite(str(out / f"right_{i:03d}.png"), right)
    world.calibration.save(out / "stereo.yaml")
    print(f"wrote {frames} {phantom} pairs and stereo.yaml to {out}")


def register(app: typer.Typer) -> None:
    """Add `sim-render` to the app."""
    app.command("sim-render")(sim_render)
