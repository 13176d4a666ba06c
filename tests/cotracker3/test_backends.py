"""The tracking-interface adapters: emission order and latency, state handling, stereo."""

from __future__ import annotations

import copy
import logging

import numpy as np
import pytest
import torch

from tracking.cotracker3 import predictor
from tracking.cotracker3.backends import (
    CoTrackerOnlineTracker,
    CoTrackerStereoMatcher,
    autocast_dtype,
    frame_to_tensor,
    make_point_tracker,
)
from tracking.cotracker3.model import MODEL_RESOLUTION
from tracking.cotracker3.offline import CoTracker3Offline
from tracking.cotracker3.online import CoTracker3Online
from tracking.cotracker3.predictor import OfflinePredictor, OnlinePredictor
from tracking.interfaces import PointTracker, StereoMatcher

SMALL = (32, 48)  # a small model resolution and few virtual tracks keep these tests quick
FEW = 4
PTS = np.array([[20.0, 15.0], [40.0, 30.0]])


@pytest.fixture(scope="module")
def small_online() -> CoTracker3Online:
    torch.manual_seed(0)
    return CoTracker3Online(model_resolution=SMALL, num_virtual_tracks=FEW).eval()


def _frames(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    return [np.roll(base, (i, 2 * i), axis=(0, 1)) for i in range(n)]


def _stream(tracker: CoTrackerOnlineTracker, frames: list[np.ndarray]):
    tracker.initialize(frames[0], PTS)
    per_update = [tracker.update(f) for f in frames[1:]]
    return per_update, tracker.flush()


def test_protocols(small_online) -> None:
    assert isinstance(CoTrackerOnlineTracker(small_online), PointTracker)
    assert isinstance(
        CoTrackerStereoMatcher(CoTracker3Offline(model_resolution=SMALL, num_virtual_tracks=FEW)),
        StereoMatcher,
    )


def test_short_stream_is_reported_on_flush(small_online) -> None:
    per_update, tail = _stream(CoTrackerOnlineTracker(small_online), _frames(10))
    assert all(batch == [] for batch in per_update)
    assert [r.frame_index for r in tail] == list(range(1, 10))
    assert tail[0].points_xy.shape == (2, 2) and tail[0].visible.dtype == bool


def test_stream_ending_on_a_step_keeps_last_window(small_online) -> None:
    per_update, tail = _stream(CoTrackerOnlineTracker(small_online), _frames(24))
    assert [len(b) for b in per_update if b] == [7, 8]
    assert small_online.state.ind == 16  # no tail window was run
    assert [r.frame_index for r in tail] == list(range(16, 24))


def test_every_frame_mode(small_online) -> None:
    frames = _frames(20)  # speculative windows before and after the first committed one
    per_update, tail = _stream(CoTrackerOnlineTracker(small_online, emit="every_frame"), frames)
    assert [[r.frame_index for r in b] for b in per_update] == [[i] for i in range(1, 20)]
    assert tail == []
    committed = small_online.state.coords
    # The speculative windows leave the committed state exactly as the windowed mode has it.
    windowed = CoTrackerOnlineTracker(small_online)
    windowed.initialize(frames[0], PTS)
    for f in frames[1:]:
        windowed.update(f)
    assert committed is not None and torch.equal(committed, small_online.state.coords)


def test_online_state_stays_bounded(small_online) -> None:
    """Over a long stream the state holds the 8 overlap frames only, each call returns its
    own window, and a model given a copy of the state mid-stream continues identically
    (nothing from earlier frames is needed)."""
    g = torch.Generator().manual_seed(1)
    video = torch.rand(1, 8 * 20 + 8, 3, *SMALL, generator=g) * 255
    queries = torch.tensor([[[0.0, 10.0, 10.0], [37.0, 30.0, 20.0], [150.0, 40.0, 25.0]]])
    small_online.init_video_online_processing()
    twin = CoTracker3Online(model_resolution=SMALL, num_virtual_tracks=FEW).eval()
    twin.load_state_dict(small_online.state_dict())
    with torch.no_grad():
        for k in range(20):
            if k == 12:
                twin.state = copy.deepcopy(small_online.state)
            chunk = video[:, 8 * k : 8 * k + 16]
            coords, vis, conf = small_online(chunk, queries, iters=1)
            st = small_online.state
            assert coords.shape == (1, 16, 3, 2) and vis.shape == conf.shape == (1, 16, 3)
            assert st.ind == 8 * (k + 1)
            assert st.coords is not None and st.vis is not None and st.conf is not None
            assert st.coords.shape[1] == st.vis.shape[1] == st.conf.shape[1] == 8
            assert st.cache.frames is not None and st.cache.frames.shape[1] == 16
            if k >= 12:
                for a, b in zip((coords, vis, conf), twin(chunk, queries, iters=1), strict=True):
                    assert torch.equal(a, b)


def test_tracker_reports_only_new_frames(small_online) -> None:
    """The tracker converts the new frames only: its latest prediction is one window."""
    tracker = CoTrackerOnlineTracker(small_online)
    frames = _frames(8 * 5 + 3)
    tracker.initialize(frames[0], PTS)
    reported = []
    for f in frames[1:]:
        reported += [r.frame_index for r in tracker.update(f)]
        if tracker._last is not None:
            assert tracker._last.tracks.shape[1] == 16
            assert tracker._last.first_frame == tracker.predictor.next_frame - 8
    reported += [r.frame_index for r in tracker.flush()]
    assert reported == list(range(1, len(frames)))


def test_frame_conversion() -> None:
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 0] = 10  # blue
    t = frame_to_tensor(bgr)
    assert t.shape == (3, 4, 5) and t[2].max() == 10 and t[0].max() == 0
    assert frame_to_tensor(np.full((4, 5), 7, np.uint8)).unique().tolist() == [7.0]


def test_stereo_matcher_shapes_and_checks() -> None:
    torch.manual_seed(0)
    matcher = CoTrackerStereoMatcher(
        CoTracker3Offline(model_resolution=SMALL, num_virtual_tracks=FEW).eval()
    )
    left, right = _frames(2)
    result = matcher.match(left, right, PTS)
    assert result.points_right_xy.shape == (2, 2)
    assert result.valid.dtype == bool and result.score.shape == (2,)
    with pytest.raises(ValueError):
        matcher.match(left, right[:-1], PTS)


def test_stereo_matcher_reports_its_pixel_size() -> None:
    # It tracks at the model's input size (384 x 512 rows and columns by default): one of its
    # rows spans 1079 / 383 rows of a 1080p image, what the epipolar tolerance counts in.
    matcher = CoTrackerStereoMatcher(CoTracker3Offline(num_virtual_tracks=FEW))
    assert matcher.predictor.interp_shape == MODEL_RESOLUTION == (384, 512)
    assert matcher.px_per_match_px((1080, 1920, 3)) == pytest.approx(1079 / 383)
    assert matcher.px_per_match_px((1080, 1920)) == pytest.approx(2.817, abs=1e-3)
    small = CoTrackerStereoMatcher(
        CoTracker3Offline(model_resolution=SMALL, num_virtual_tracks=FEW)
    )
    assert small.px_per_match_px((63, 80, 3)) == pytest.approx(2.0)


def test_missing_weights_raise_file_not_found(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="weights download"):
        make_point_tracker(weights=tmp_path / "scaled_online.pth", device="cpu")


def test_online_predictor_needs_start(small_online) -> None:
    with pytest.raises(RuntimeError, match="start"):
        OnlinePredictor(small_online).step(torch.zeros(1, 16, 3, 32, 48))


def test_autocast_path_runs(monkeypatch) -> None:
    """bf16 autocast (on a CPU with bf16 instructions) runs end to end, returns float32 and
    really computes in bf16; on one without, the predictor runs float32."""
    torch.manual_seed(0)
    model = CoTracker3Offline(model_resolution=SMALL, num_virtual_tracks=FEW).eval()
    video = torch.from_numpy(np.stack(_frames(2))).permute(0, 3, 1, 2).float()[None]
    queries = torch.tensor([[[0.0, 20.0, 15.0]]])
    exact = OfflinePredictor(model)(video, queries)
    monkeypatch.setattr(predictor, "cpu_has_bf16", lambda: False)
    plain = OfflinePredictor(model, amp_dtype=torch.bfloat16)(video, queries)
    assert torch.equal(plain.tracks, exact.tracks)  # no (emulated, slow) bf16 here
    monkeypatch.setattr(predictor, "cpu_has_bf16", lambda: True)
    pred = OfflinePredictor(model, amp_dtype=torch.bfloat16)(video, queries)
    assert pred.tracks.dtype == torch.float32 and torch.isfinite(pred.tracks).all()
    assert not torch.equal(pred.tracks, exact.tracks)  # a bf16 run is not the float32 run


def test_amp_choice_per_device(monkeypatch, caplog) -> None:
    """Autocast on CUDA; on CPU bf16 only where the CPU has bf16 instructions (a warning
    says when it is ignored); anything else refused."""
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert autocast_dtype(None, cpu) is None
    assert autocast_dtype("fp16", cuda) is torch.float16
    assert autocast_dtype("bf16", cuda) is torch.bfloat16
    monkeypatch.setattr(predictor, "cpu_has_bf16", lambda: False)
    with caplog.at_level(logging.WARNING, logger="tracking.cotracker3.backends"):
        assert autocast_dtype("bf16", cpu) is None
        assert autocast_dtype("fp16", cpu) is None
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 2 and all("ignored on cpu" in m and "float32" in m for m in warned)
    assert not any("faster" in r.getMessage() for r in caplog.records)
    monkeypatch.setattr(predictor, "cpu_has_bf16", lambda: True)
    assert autocast_dtype("bf16", cpu) is torch.bfloat16
    assert autocast_dtype("fp16", cpu) is None
    with pytest.raises(ValueError, match="amp must be one of"):
        autocast_dtype("int8", cpu)


def test_cpu_bf16_detection(monkeypatch) -> None:
    """Native bf16 is read from torch's CPU checks, else from the cpuinfo flags."""
    predictor.cpu_has_bf16.cache_clear()
    try:
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
        flags = {"plain": "flags\t: fpu avx2 avx512f\n", "bf16": "flags\t: avx2 avx512_bf16\n"}
        for name, text in flags.items():
            monkeypatch.setattr(predictor.Path, "read_text", lambda self, t=text: t)
            predictor.cpu_has_bf16.cache_clear()
            assert predictor.cpu_has_bf16() is (name == "bf16")
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True, raising=False)
        predictor.cpu_has_bf16.cache_clear()
        assert predictor.cpu_has_bf16()
    finally:
        predictor.cpu_has_bf16.cache_clear()
