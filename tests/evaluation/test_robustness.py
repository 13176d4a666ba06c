"""Runs the evaluation cannot measure fully: too short or still for a latency, gaps in the robot
log, a single positioned frame, runs that did not finish."""

from __future__ import annotations

import csv
import io
import json
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lab.evaluation.align import truth_at
from lab.evaluation.batch import evaluate_runs, load_and_evaluate
from lab.evaluation.latency import session_latency_s
from lab.evaluation.metrics import evaluate_run
from lab.evaluation.results import results_csv
from lab.evaluation.run import RunData
from lab.report.markdown import runs_table, write_report
from tests.evaluation.test_cli import _write_run
from tests.evaluation.test_metrics import CAL, R, _path, _run


def _still(run_id: str) -> RunData:
    """A complete run where neither the robot nor the tracked point moved (noise only)."""
    run = _run(run_id=run_id)
    rng = np.random.default_rng(0)
    n, m = len(run.track_t_s), len(run.truth_t_s)
    cam = run.track_position_cam_mm[0] + rng.normal(0, 0.01, (n, 3))
    truth = run.truth_position_mm[0] + rng.normal(0, 0.005, (m, 3))
    return replace(run, track_position_cam_mm=cam, truth_position_mm=truth)


def test_a_still_run_gives_no_latency_estimate(caplog: pytest.LogCaptureFixture) -> None:
    moving = _run(delay_s=0.05, run_id="moving")
    with caplog.at_level(logging.WARNING):
        latency, per_run = session_latency_s([_still("still"), moving])
    assert list(per_run) == ["moving"] and latency == pytest.approx(0.05, abs=0.003)
    assert "run still gives no latency estimate" in caplog.text
    with caplog.at_level(logging.WARNING):
        assert session_latency_s([_still("still")]) == (0.0, {})
    assert "no run gave a latency estimate; 0 s applied" in caplog.text


def test_copies_of_one_run_each_give_their_latency_estimate() -> None:
    # a session and its re-tracked copies: one run id, and every copy's estimate counts
    runs = [replace(_run(delay_s=d, run_id="r"), meta=replace(_run().meta, run_id="r", backend=b))
            for d, b in ((0.03, "classical"), (0.05, "cotracker3"), (0.07, "cotracker3"))]  # fmt: skip
    latency, per_run = session_latency_s(runs)
    assert list(per_run) == ["r", "r (cotracker3)", "r (cotracker3) #2"]
    assert latency == pytest.approx(0.05, abs=0.003)


def test_a_run_too_short_for_a_latency_is_left_out_not_fatal(
    caplog: pytest.LogCaptureFixture,
) -> None:
    run = _run(run_id="short")
    valid = np.zeros(len(run.track_t_s), bool)
    valid[:20] = True  # 0.5 .. 1.13 s, against a robot log of 0.5 .. 1.2 s
    cut = (run.truth_t_s >= 0.5) & (run.truth_t_s <= 1.2)
    short = replace(
        run,
        track_valid=valid,
        truth_t_s=run.truth_t_s[cut],
        truth_position_mm=run.truth_position_mm[cut],
    )
    with caplog.at_level(logging.WARNING):
        latency, per_run = session_latency_s([short, _run(delay_s=0.02, run_id="ok")])
    assert list(per_run) == ["ok"] and latency == pytest.approx(0.02, abs=0.003)
    assert "run short gives no latency estimate: too few video samples" in caplog.text
    valid[5:] = False  # left out before the fit, and said so (it was silent)
    with caplog.at_level(logging.WARNING):
        session_latency_s(
            [replace(short, track_valid=valid, meta=replace(short.meta, run_id="few"))]
        )
    assert "run few gives no latency estimate: 5 frames tracked, 20 needed" in caplog.text


def test_frames_in_a_gap_of_the_robot_log_are_not_compared(
    caplog: pytest.LogCaptureFixture,
) -> None:
    run = _run(run_id="gap")
    kept = (run.truth_t_s < 2.0) | (run.truth_t_s > 4.0)  # feedback lost for 2 s
    gap = replace(run, truth_t_s=run.truth_t_s[kept], truth_position_mm=run.truth_position_mm[kept])
    full, _ = evaluate_run(run, CAL)
    with caplog.at_level(logging.WARNING):
        m, paths = evaluate_run(gap, CAL)
    before, after = gap.truth_t_s[gap.truth_t_s < 3][-1], gap.truth_t_s[gap.truth_t_s > 3][0]
    in_gap = int(np.sum((run.track_t_s > before) & (run.track_t_s < after)))
    assert in_gap >= 60 and m.n_valid == full.n_valid - in_gap
    assert not np.any((paths.t_s > before) & (paths.t_s < after))
    assert m.max_error_mm < 1e-3  # interpolated across the gap it was 16.6 mm
    assert f"run gap: {in_gap} frames fall in gaps of the robot log" in caplog.text


def test_a_run_positioned_in_its_first_frame_only_has_no_error_figure() -> None:
    run = _run(offset_robot_mm=(0, 0, 3.0))
    valid = np.zeros(len(run.track_t_s), bool)
    valid[0] = True  # the target lost after the first frame
    m, _ = evaluate_run(replace(run, track_valid=valid), CAL)
    assert (m.n_valid, m.n_frames) == (1, len(run.track_t_s))
    assert np.isnan(m.mean_error_mm) and np.isnan(m.max_error_mm)  # it was 0.0 mm


def test_an_unfinished_run_is_marked_in_results_csv_and_the_report(tmp_path: Path) -> None:
    lost = _run(run_id="lost")
    lost = replace(lost, track_valid=np.zeros(len(lost.track_t_s), bool))
    runs = [_run(run_id="done"), _run(run_id="cut", complete=False), lost]
    results, _ = evaluate_runs(runs, CAL, include_incomplete=True)
    rows = list(csv.DictReader(io.StringIO(results_csv(results))))
    assert [(r["run_id"], r["complete"]) for r in rows][:2] == [("done", "True"), ("cut", "False")]
    table = runs_table(results)
    assert "| done |" in table[2] and "| cut (incomplete) |" in table[3]
    assert "| n/a / n/a / n/a | 0/" in table[4]  # no frame compared: no shares (was nan%)
    report = write_report(results, tmp_path).read_text()
    assert "1 of them did not finish" in report


def _tracked_exactly(run: RunData, truth_mm: np.ndarray) -> RunData:
    """`run` with the robot log's positions `truth_mm` and a tracker that follows them exactly."""
    moved = replace(run, truth_position_mm=truth_mm)
    cam = (truth_at(moved, run.track_t_s) - CAL.matrix[:, 3]) @ R  # robot -> camera frame
    return replace(moved, track_position_cam_mm=cam)


def _log_without(run: RunData, t0_s: float, t1_s: float) -> RunData:
    cut = (run.truth_t_s > t0_s) & (run.truth_t_s < t1_s)
    return replace(
        run, truth_t_s=run.truth_t_s[~cut], truth_position_mm=run.truth_position_mm[~cut]
    )


def test_a_gap_where_the_robot_stood_still_is_interpolated() -> None:
    # mid-run the robot holds still from 3.9 to 4.5 s, and the log has no sample from 4.0 to 4.4
    run = _run(run_id="pause")
    t = run.truth_t_s
    exact = _tracked_exactly(run, _path(np.where(t < 3.9, t, np.maximum(t - 0.6, 3.9))))
    m, paths = evaluate_run(_log_without(exact, 4.0, 4.4), CAL)
    assert m.n_valid == m.n_frames  # no frame dropped: the robot did not move in the gap
    assert np.any((paths.t_s > 4.0) & (paths.t_s < 4.4)) and m.max_error_mm < 1e-3


def test_a_gap_where_the_robot_went_out_and_came_back_is_not_compared() -> None:
    # the path retraces itself from 4.2 s: the log's samples either side of the gap coincide
    run = _run(run_id="there and back")
    t = run.truth_t_s
    exact = _tracked_exactly(run, _path(np.where(t < 4.2, t, 8.4 - t)))
    m, paths = evaluate_run(_log_without(exact, 3.5, 4.9), CAL)
    assert not np.any((paths.t_s > 3.5) & (paths.t_s < 4.9))
    assert m.max_error_mm < 1e-3  # interpolated straight across, it was 12.3 mm
    # a robot log sampled at 1 Hz in motion: its median interval flagged no gap (9.1 mm max error)
    sparse = replace(exact, truth_t_s=t[::250], truth_position_mm=exact.truth_position_mm[::250])
    assert evaluate_run(sparse, CAL)[0].n_valid <= 1


def test_frames_of_the_robot_at_rest_before_and_after_its_motion_are_not_compared() -> None:
    run = _run(run_id="rests")
    t = run.truth_t_s
    still = _tracked_exactly(run, _path(np.clip(t, 2.0, 6.0)))  # moving from 2 s to 6 s only
    drift = still.track_position_cam_mm.copy()
    drift[run.track_t_s > 6.5] += 1.0  # the tracker drifts once the scene is still
    m, paths = evaluate_run(replace(still, track_position_cam_mm=drift), CAL)
    moving = (run.track_t_s >= 2.0) & (run.track_t_s <= 6.0)
    assert abs(m.n_frames - int(moving.sum())) <= 1 and m.n_valid == m.n_frames
    assert abs(paths.t_s[0] - 2.0) < 0.04 and abs(paths.t_s[-1] - 6.0) < 0.04
    assert m.mean_error_mm < 1e-3  # with the frames at rest it was 0.31 mm, the drift


def test_a_malformed_record_makes_its_run_unreadable_not_the_batch(tmp_path: Path) -> None:
    _write_run(tmp_path / "a", "a", "z", 10.0, 0.5, "complete")
    _write_run(tmp_path / "b", "b", "z", 10.0, 0.5, "complete")
    log_path = tmp_path / "b" / "robot.jsonl"
    lines = log_path.read_text().splitlines()
    record = json.loads(lines[5])
    record["pose"] = None
    lines[5] = json.dumps(record)
    log_path.write_text("\n".join(lines) + "\n")
    done = load_and_evaluate([tmp_path], CAL, video_latency_s=0.0)
    assert [r.meta.run_id for r in done.results] == ["a"]
    (why,) = done.skipped
    assert why.startswith("b (unreadable: ") and "robot.jsonl: record 6 is malformed" in why


def test_a_latency_beyond_the_scanned_range_is_not_taken_for_its_edge(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level(logging.WARNING):
        latency, per_run = session_latency_s([_run(delay_s=0.4, run_id="slow")])
    assert (latency, per_run) == (0.0, {})  # it was 0.300 s, the scan's edge
    assert "run slow gives no latency estimate: its best lag +300 ms is the edge" in caplog.text


def test_a_session_with_an_unreadable_run_evaluates_the_others(tmp_path: Path) -> None:
    # The session's evaluation (`stereotap run`, the demo) stopped at the first such run.
    from lab.session import evaluate_session

    runs = tmp_path / "runs"
    _write_run(runs / "a", "a", "z", 10.0, 0.5, "complete")
    _write_run(runs / "b", "b", "z", 10.0, 0.5, "aborted")
    (runs / "b" / "tracks.jsonl").write_text("")  # aborted before its first frame
    evaluation = evaluate_session(runs, CAL, tmp_path)
    assert [r.meta.run_id for r in evaluation.results] == ["a"]
    assert any(s.startswith("b (unreadable: ") for s in evaluation.skipped), evaluation.skipped
    assert "b (unreadable" in evaluation.report.read_text()
    again = evaluate_session(runs, CAL, tmp_path / "led", led_latency_s=0.0349)
    assert "; the LED check gave 34.9 ms)" in again.report.read_text()  # beside the estimate


def test_a_robot_log_with_a_nan_timestamp_is_refused() -> None:
    # np.diff around a NaN is NaN, and NaN <= 0 is False: the check let it through.
    run = _run(run_id="nan")
    t = run.truth_t_s.copy()
    t[5] = np.nan
    with pytest.raises(ValueError, match="finite, increasing timestamps"):
        replace(run, truth_t_s=t)


def test_evaluated_incomplete_runs_give_the_latency_where_no_complete_run_does(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """An interrupted session evaluated with --include-incomplete had 0 ms applied (1.16 mm of
    error on a run 33 ms late): its incomplete runs were never asked."""
    partial = _run(delay_s=0.033, complete=False)
    assert session_latency_s([partial]) == (0.0, {})  # not evaluated: not asked
    with caplog.at_level(logging.WARNING):
        latency, per_run = session_latency_s([partial], include_incomplete=True)
    assert latency == pytest.approx(0.033, abs=0.002) and len(per_run) == 1
    assert "estimated from 1 incomplete runs" in caplog.text
    complete = _run(delay_s=0.02, run_id="done")
    latency, _ = session_latency_s([partial, complete], include_incomplete=True)
    assert latency == pytest.approx(0.02, abs=0.002)  # complete runs first
