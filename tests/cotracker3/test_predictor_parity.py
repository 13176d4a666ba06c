"""Predictors at model resolution 384x512 against the reference predictors.

Tracks are compared in the caller's 180x240 pixels (1e-4 px) and the model's probabilities
for the query tracks at 1e-5. The 36 support-grid tracks of the online case are held to
5e-4 px / 2e-5 at 384x512: there the reference's own float32 result is 2.6e-4 px / 1.25e-5
away from a float64 run of the same model (measured), so no float32 implementation that
orders operations differently can be held tighter.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tracking.cotracker3.backends import CoTrackerOnlineTracker
from tracking.cotracker3.offline import CoTracker3Offline
from tracking.cotracker3.online import CoTracker3Online
from tracking.cotracker3.predictor import (
    OfflinePredictor,
    OnlinePredictor,
    grid_points,
    resize_video,
)

from .parity import COORD_TOL_PX, PROB_TOL, max_diff, stitch

N_QUERIES = 9
SUPPORT_COORD_TOL_PX = 5e-4
SUPPORT_PROB_TOL = 2e-5


def test_resize_matches_reference(predictor_case) -> None:
    frame0 = resize_video(torch.from_numpy(predictor_case["video"][:, :1]), (384, 512))
    assert max_diff(frame0[0, 0], predictor_case["off_model_input_frame0"]) <= 1e-4


def test_support_grid_matches_reference(predictor_case) -> None:
    grid = grid_points(6, (384, 512))
    assert max_diff(grid[0], predictor_case["off_model_queries"][0, N_QUERIES:, 1:]) <= 1e-4


def test_offline_predictor(offline_model: CoTracker3Offline, predictor_case) -> None:
    offline_model.set_fast(False)
    video = torch.from_numpy(predictor_case["video"][:, :16])
    pred = OfflinePredictor(offline_model)(video, torch.from_numpy(predictor_case["queries"]))
    assert max_diff(pred.tracks, predictor_case["off_tracks"]) <= COORD_TOL_PX
    assert np.array_equal(pred.visible.numpy(), predictor_case["off_visible"])
    assert max_diff(pred.vis, predictor_case["off_model_vis"][:, :, :N_QUERIES]) <= PROB_TOL
    assert max_diff(pred.conf, predictor_case["off_model_conf"][:, :, :N_QUERIES]) <= PROB_TOL


class _RawHistory:
    """Records the model's raw outputs (all tracks, model pixels) window by window, stitched
    into the whole history as the reference returns it."""

    def __init__(self, model: CoTracker3Online) -> None:
        self.history: tuple[torch.Tensor, ...] | None = None
        self.step = model.step
        self.handle = model.register_forward_hook(self._record)

    def _record(self, model: CoTracker3Online, _inputs, outputs) -> None:
        start = model.state.ind - self.step  # the hook runs after the state has advanced
        self.history = stitch(self.history, outputs, start)


def _check_model_outputs(raw: _RawHistory, case, prefix: str, k: int) -> None:
    """The raw model history after window k: query-track probabilities, support tracks.

    (Query-track coordinates are checked as tracks, in the caller's pixels.)
    """
    assert raw.history is not None
    outputs = dict(zip(("coords", "vis", "conf"), raw.history, strict=True))
    for name, value in outputs.items():
        ref = case[f"{prefix}w{k}_model_{name}"]
        if name != "coords":
            diff = max_diff(value[:, :, :N_QUERIES], ref[:, :, :N_QUERIES])
            assert diff <= PROB_TOL, f"{prefix}w{k} {name}: {diff:.3g}"
        if ref.shape[2] > N_QUERIES:
            tol = SUPPORT_COORD_TOL_PX if name == "coords" else SUPPORT_PROB_TOL
            diff = max_diff(value[:, :, N_QUERIES:], ref[:, :, N_QUERIES:])
            assert diff <= tol, f"{prefix}w{k} support {name}: {diff:.3g}"


def test_online_predictor_with_support_grid(online_model: CoTracker3Online, predictor_case):
    online_model.set_fast(False)
    case = predictor_case
    predictor = OnlinePredictor(online_model, add_support_grid=True)
    predictor.start((180, 240), torch.from_numpy(case["queries"]))
    assert predictor.queries is not None
    assert max_diff(predictor.queries, case["onsg_model_queries"]) <= 1e-4
    video = torch.from_numpy(case["video"])
    raw = _RawHistory(online_model)
    history = None
    try:
        for k, (a, b) in enumerate(zip(case["on_chunk_start"], case["on_chunk_end"], strict=True)):
            assert predictor.next_frame == a
            pred = predictor.step(video[:, a:b])
            assert pred.first_frame == a and pred.tracks.shape[1] == b - a
            history = stitch(history, (pred.tracks, pred.visible), int(a))
            assert max_diff(history[0], case[f"onsg_w{k}_tracks"]) <= COORD_TOL_PX
            assert np.array_equal(history[1].numpy(), case[f"onsg_w{k}_visible"])
            _check_model_outputs(raw, case, "onsg_", k)
    finally:
        raw.handle.remove()


@pytest.fixture(scope="module")
def tracked_stream(online_model: CoTracker3Online, predictor_case):
    """The online predictor case fed frame by frame through the tracking backend."""
    online_model.set_fast(False)
    video = predictor_case["video"][0]  # (28, 3, 180, 240) RGB
    frames = [
        np.ascontiguousarray(f.transpose(1, 2, 0)[:, :, ::-1]).astype(np.uint8) for f in video
    ]
    tracker = CoTrackerOnlineTracker(online_model)
    pts = predictor_case["queries"][0, :, 1:].astype(np.float64)
    raw = _RawHistory(online_model)
    try:
        first = tracker.initialize(frames[0], pts)
        per_update = [tracker.update(f) for f in frames[1:]]
        tail = tracker.flush()
    finally:
        raw.handle.remove()
    return tracker, first, per_update, tail, raw


def test_online_predictor_through_tracker(online_model, tracked_stream, predictor_case) -> None:
    """Windows (0,16), (8,24) and the tail (16,28): the reference predictor's calls."""
    tracker, first, per_update, tail, raw = tracked_stream
    results = [r for batch in per_update for r in batch] + tail
    assert [r.frame_index for r in results] == list(range(1, 28))
    tracks = np.stack([first.points_xy] + [r.points_xy for r in results])
    ref = predictor_case["on_w2_tracks"][0]
    assert np.abs(tracks[1:] - ref[1:]).max() <= COORD_TOL_PX
    assert np.abs(tracks[0] - predictor_case["queries"][0, :, 1:]).max() == 0
    assert not any(r.visible.any() for r in results)  # vis * conf stays below 0.6 here
    _check_model_outputs(raw, predictor_case, "on_", 2)


def test_tracker_emits_with_window_latency(tracked_stream) -> None:
    """Frames 1-7 final at frame 15, 8-15 at frame 23, the rest on flush."""
    tracker, _, per_update, tail, _ = tracked_stream
    assert tracker.latency_frames == 15
    emitted_at = {r.frame_index: i + 1 for i, batch in enumerate(per_update) for r in batch}
    assert {f: emitted_at[f] for f in (1, 7, 8, 15)} == {1: 15, 7: 15, 8: 23, 15: 23}
    assert [r.frame_index for r in tail] == list(range(16, 28))
