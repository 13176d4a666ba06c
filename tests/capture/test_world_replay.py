"""End to end on the simulated world: mock cameras render the phantom as the robot moves, the
recording is re-tracked by the project's Tracker3D (classical backend) through `stereotap replay`,
the replayed 3D track equals the one tracked live, and `stereotap evaluate` reads the copy."""

from __future__ import annotations

import csv
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from drivers.cameras import iter_frames
from lab.cli import app
from lab.recording import Recorder, RunReader
from lab.recording.replay import build_tracker, query_points, run_geometry
from mocks.cameras import CameraFaults, MockStereoCamera
from mocks.world.config import WorldConfig
from mocks.world.world import StereoWorld
from protocol.calibration import CameraToRobot
from protocol.pose import Pose
from protocol.records import RobotSample
from protocol.rig import RigConfig
from protocol.trajectory import TrajectorySpec, generate_trajectory

pytestmark = pytest.mark.slow


class HomeOrientedSource:
    def __init__(self, world: StereoWorld, t0_s: float) -> None:
        centre = world.home_pose.position_mm
        spec = TrajectorySpec(
            stage="xyz", speed_mm_s=20.0, duration_s=2.0, box_mm=(8, 8, 8), centre_mm=centre, seed=1
        )
        self.trajectory = generate_trajectory(spec)
        self.quat = world.home_pose.quat_wxyz
        self.t0_s = t0_s

    def actual_pose_at(self, t_s: float) -> Pose:
        return Pose.from_position(self.trajectory.position_at(t_s - self.t0_s), self.quat)


def key(samples):
    return [(s.frame_seq, s.t_s, s.position_mm, s.n_inliers, s.n_points) for s in samples]


def test_world_recording_replays_to_identical_tracks_and_evaluates(tmp_path, monkeypatch):
    world = StereoWorld(WorldConfig(blur=False))
    source = HomeOrientedSource(world, t0_s=50.0)
    cam = MockStereoCamera(
        world, source, fps=30, simulated=True, t0_s=50.0, faults=CameraFaults(latency_s=0.04)
    )
    session = tmp_path / "session"
    run = session / "runs" / "RUN-1"
    # recorded live by another backend: the re-tracked copy must name the one it used
    meta = {"run_id": "RUN-1", "phantom": "tissue", "stage": "xyz", "velocity_mm_s": 20.0,
            "trajectory": "r0-s1", "n_points": 9, "backend": "cotracker3"}  # fmt: skip
    notes = {"run_meta": meta}
    with Recorder(
        run, fps=30, config=RigConfig(), calibration=world.calibration, notes=notes
    ) as rec:
        for k in range(int(0.5 * 250)):  # the robot at 250 Hz on the cameras' clock
            t_s = 50.0 + k / 250
            rec.write_robot(RobotSample(t_s, t_s - 50.0, source.actual_pose_at(t_s), k))
        reader = RunReader(run)
        tracker, used = build_tracker("classical", run_geometry(reader))
        for k, frame in enumerate(iter_frames(cam, count=12)):
            rec.write_frame(frame)
            if k == 0:
                samples = [tracker.initialize(frame, query_points(reader, frame.left.shape))]
            else:
                samples = tracker.update(frame)
            for s in samples:
                rec.write_track(s)
        for s in tracker.flush():
            rec.write_track(s)
    assert used == "classical"
    live = RunReader(run).tracks()
    assert len(live) == 12 and all(s.valid for s in live)
    # the tracked motion follows the robot (camera frame, relative to the start)
    moved = np.linalg.norm(np.subtract(live[-1].position_mm, live[0].position_mm))
    truth = np.linalg.norm(
        source.trajectory.position_at(11 / 30) - source.trajectory.position_at(0)
    )
    assert moved == pytest.approx(truth, abs=1.0)
    CameraToRobot(kind="rigid", T_robot_cam=world.truth.T_robot_cam[:3]).save(
        session / "camera_to_robot.json"
    )

    out = tmp_path / "retracked"
    result = CliRunner().invoke(
        app, ["replay", str(session / "runs"), "--backend", "classical", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert f"evaluate with: stereotap evaluate {out}" in result.output
    copy = RunReader(out / "RUN-1")
    assert copy.status == "complete" and copy.manifest.video.codec == "none"
    retracked = copy.manifest.notes["retrack"]
    assert retracked["backend"] == "classical" and retracked["source_backend"] == "cotracker3"
    assert copy.manifest.notes["backend_reason"] == "re-tracked offline with classical"
    assert key(copy.tracks()) == key(live)
    assert copy.robot() == RunReader(run).robot()
    assert (out / "camera_to_robot.json").is_file()

    # the copy is a run folder `evaluate` reads, with the backend it was re-tracked with
    result = CliRunner().invoke(
        app, ["evaluate", str(out), "--latency-s", "0.04", "--out", str(tmp_path / "ev")]
    )
    assert result.exit_code == 0, result.output
    (row,) = csv.DictReader((tmp_path / "ev" / "results.csv").open())
    assert row["run_id"] == "RUN-1" and row["backend"] == "classical"
    assert float(row["mean_error_mm"]) < 0.5
    # evaluated with the run it came from: two rows, told apart by backend and folder
    both = ["evaluate", str(session / "runs"), str(out), "--latency-s", "0.04"]
    result = CliRunner().invoke(app, [*both, "--out", str(tmp_path / "ev2")])
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader((tmp_path / "ev2" / "results.csv").open()))
    assert [(r["backend"], r["folder"]) for r in rows] == [
        ("cotracker3", str(run)), ("classical", str(out / "RUN-1"))
    ]  # fmt: skip

    # a second replay into the same folder is refused before any work, and so is one into
    # the recording itself
    again = CliRunner().invoke(app, ["replay", str(run), "--out", str(out)])
    assert again.exit_code != 0 and "RUN-1: already exists" in str(again.exception)
    # --resume keeps a finished copy, refuses one of another backend, redoes an unfinished one
    resume = ["replay", str(run), "--out", str(out), "--resume"]
    kept = CliRunner().invoke(app, [*resume, "--backend", "classical"])
    assert kept.exit_code == 0 and f"kept {out / 'RUN-1'}" in kept.output
    weights = tmp_path / "weights"  # there (as files), so that the backend passes its check
    weights.mkdir()
    for kind in ("online", "offline"):
        (weights / f"scaled_{kind}.pth").write_bytes(b"")
    monkeypatch.setenv("STEREOTAP_WEIGHTS_DIR", str(weights))
    other = CliRunner().invoke(app, [*resume, "--backend", "cotracker3"])
    assert "re-tracked with --backend classical, not cotracker3" in str(other.exception)
    manifest = out / "RUN-1" / "manifest.json"
    manifest.write_text(manifest.read_text().replace('"complete"', '"running"', 1))
    (out / "RUN-1" / "tracks.jsonl").write_text("")  # as a killed re-track leaves it
    redone = CliRunner().invoke(app, [*resume, "--backend", "classical"])
    assert redone.exit_code == 0 and "kept" not in redone.output
    assert key(RunReader(out / "RUN-1").tracks()) == key(live)
    inside = CliRunner().invoke(app, ["replay", str(run), "--out", str(run / "x")])
    assert "is inside the run folder" in str(inside.exception)


def test_replay_takes_the_query_points_from_the_runs_spec() -> None:
    # The spec's grid is the one the lab tracked; the rig config's tracking section no longer
    # carries one (older runs recorded it there, and still replay with it).
    def reader(notes: dict, config: dict | None) -> RunReader:
        return SimpleNamespace(manifest=SimpleNamespace(notes=notes, config=config))  # type: ignore[return-value]

    shape = (1080, 1920)
    spec = {"run_spec": {"grid_size": 5, "template_px": 200}}
    points = query_points(reader(spec, {"tracking": {"backend": "classical"}}), shape)
    assert len(points) == 25 and np.ptp(points[:, 0]) > 100
    older = {"tracking": {"grid_size": 4, "template_px": 100}}
    assert len(query_points(reader({}, older), shape)) == 16
    assert len(query_points(reader({}, None), shape)) == 9
