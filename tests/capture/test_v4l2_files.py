"""The OpenCV capture path (the one CAP_V4L2 uses) on video files, and its errors."""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.cameras import (
    CameraError,
    DeviceMissingError,
    FormatNotSupportedError,
    NoFramesError,
    iter_frames,
)
from drivers.cameras.v4l2 import V4L2StereoCamera
from protocol.rig import CameraConfig

W, H, N = 64, 48, 30


def write_video(path: Path, offset: int, width: int = W) -> None:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"HFYU"), 30, (width, H))
    assert vw.isOpened()
    for k in range(N):
        vw.write(np.full((H, width, 3), (k * 5 + offset) % 256, np.uint8))
    vw.release()


def config(left: Path, right: Path | None, **kw) -> CameraConfig:
    return CameraConfig(
        left_device=str(left),
        right_device=str(right) if right else None,
        **{"width": W, "height": H, "fps": 30, "fourcc": "HFYU", **kw},
    )


def test_pair_of_files_paced_gives_matched_pairs(tmp_path):
    write_video(tmp_path / "l.avi", 0)
    write_video(tmp_path / "r.avi", 100)
    cam = V4L2StereoCamera(
        config(tmp_path / "l.avi", tmp_path / "r.avi"), api=cv2.CAP_ANY, pace=True
    )
    try:
        frames = list(iter_frames(cam))
    finally:
        cam.close()
    assert len(frames) >= N - 2
    for f in frames:
        k = f.meta.left_seq
        assert f.meta.right_seq == k
        assert f.left[0, 0, 0] == (k * 5) % 256 and f.right[0, 0, 0] == (k * 5 + 100) % 256
    # both files run on one schedule: frame k of each is due k / 30 s after the first
    t = np.array([f.meta.t_left_s for f in frames])
    assert np.array_equal(t, [f.meta.t_right_s for f in frames])
    k = np.array([f.meta.left_seq for f in frames])
    np.testing.assert_allclose(t - t[0], (k - k[0]) / 30, atol=1e-9)


def test_side_by_side_file_splits_halves(tmp_path):
    path = tmp_path / "sbs.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"HFYU"), 30, (2 * W, H))
    for k in range(10):
        img = np.zeros((H, 2 * W, 3), np.uint8)
        img[:, :W] = k
        img[:, W:] = 200 + k
        vw.write(img)
    vw.release()
    cam = V4L2StereoCamera(config(path, None, mode="side_by_side"), api=cv2.CAP_ANY)
    try:
        frames = list(iter_frames(cam))
    finally:
        cam.close()
    assert [f.left[0, 0, 0] for f in frames] == list(range(10))
    assert [f.right[0, 0, 0] for f in frames] == [200 + k for k in range(10)]
    assert frames[0].left.shape == (H, W, 3)


def test_missing_device_is_a_clear_error(tmp_path):
    with pytest.raises(DeviceMissingError, match="no such device"):
        V4L2StereoCamera(
            CameraConfig(left_device="/dev/video-stereotap-absent", right_device="/dev/video-x")
        )
    with pytest.raises(DeviceMissingError, match="cannot open"):
        V4L2StereoCamera(config(tmp_path / "absent.avi", tmp_path / "absent2.avi"), api=cv2.CAP_ANY)


def test_wrong_size_is_format_error(tmp_path):
    write_video(tmp_path / "l.avi", 0, width=80)
    write_video(tmp_path / "r.avi", 0, width=80)
    with pytest.raises(FormatNotSupportedError, match="size 80x48 instead of 64x48"):
        V4L2StereoCamera(config(tmp_path / "l.avi", tmp_path / "r.avi"), api=cv2.CAP_ANY)


def test_no_pair_within_timeout_is_no_frames_error(tmp_path):
    write_video(tmp_path / "l.avi", 0)
    write_video(tmp_path / "r.avi", 0)
    cam = V4L2StereoCamera(
        config(tmp_path / "l.avi", tmp_path / "r.avi", fps=2), api=cv2.CAP_ANY, pace=True
    )
    try:
        cam.read(2.0)  # the first pair comes at once, the next only after 0.5 s
        with pytest.raises(NoFramesError, match=r"no stereo pair within 0\.05 s"):
            cam.read(0.05)
    finally:
        cam.close()


class BlockingCapture:
    """A device whose grab blocks (no signal: OpenCV's V4L2 select waits 10 s by default)."""

    def __init__(self) -> None:
        self.unblock = threading.Event()
        self.in_grab = False
        self.released = threading.Event()
        self.released_during_grab = False

    def grab(self) -> bool:
        self.in_grab = True
        self.unblock.wait(10.0)
        self.in_grab = False
        return False

    def release(self) -> None:
        self.released_during_grab |= self.in_grab
        self.released.set()


def test_stop_never_releases_a_device_its_thread_is_still_grabbing(monkeypatch):
    # Releasing a VideoCapture while another thread is inside grab() frees what grab() uses.
    from drivers.cameras import v4l2

    cap = BlockingCapture()
    monkeypatch.setattr(v4l2, "open_capture", lambda settings: cap)
    monkeypatch.setattr(v4l2, "_STOP_WAIT_S", 0.1)
    grabber = v4l2.OpenCVGrabber(v4l2.GrabberSettings("/dev/video-x", W, H, "YUYV", 30), print)
    grabber.start()
    deadline = time.monotonic() + 5.0
    while not cap.in_grab and time.monotonic() < deadline:
        time.sleep(0.005)
    assert cap.in_grab
    grabber.stop()  # gives up waiting: the thread is inside grab()
    cap.unblock.set()
    assert cap.released.wait(2.0)  # by the thread, once grab() returned
    assert not cap.released_during_grab


class ScriptedCapture:
    """A V4L2 device whose buffer timestamps lag their dequeue by the scripted amounts (s)."""

    def __init__(self, lags_s: list[float]) -> None:
        self.lags_s = list(lags_s)
        self.t_driver_ms = 0.0

    def grab(self) -> bool:
        if not self.lags_s:
            time.sleep(0.01)
            return False
        self.t_driver_ms = (time.monotonic() - self.lags_s.pop(0)) * 1000.0
        return True

    def retrieve(self) -> tuple[bool, np.ndarray]:
        return True, np.zeros((H, W, 3), np.uint8)

    def get(self, prop: int) -> float:
        assert prop == cv2.CAP_PROP_POS_MSEC
        return self.t_driver_ms

    def release(self) -> None:
        pass


class StallCapture(ScriptedCapture):
    """A 30 fps V4L2 device on the host's monotonic clock whose reader is held up once for
    `stall_s` before frame `stall_at`: the driver kept the `buffers` frames captured first
    (their buffer times are old when dequeued) and dropped the rest."""

    def __init__(self, frames: int, stall_at: int, stall_s: float, buffers: int = 4) -> None:
        super().__init__([])
        self.left, self.stall_at, self.stall_s, self.buffers = frames, stall_at, stall_s, buffers
        self.k = 0
        self.t0 = float("nan")
        self.stamps_s: list[float] = []

    def grab(self) -> bool:
        if self.left == 0:
            time.sleep(0.01)
            return False
        if self.k == 0:
            self.t0 = time.monotonic()
        if self.k == self.stall_at:
            time.sleep(self.stall_s)
        elif self.k > self.stall_at + self.buffers - 1 and self.stall_at >= 0:
            # frames captured during the stall, beyond the kept buffers, were dropped
            self.k = max(self.k, int((time.monotonic() - self.t0) * 30))
        t_s = self.t0 + self.k / 30
        time.sleep(max(t_s + 0.005 - time.monotonic(), 0.0))  # due, then 5 ms to dequeue
        self.t_driver_ms = t_s * 1000.0
        self.stamps_s.append(t_s)
        self.k += 1
        self.left -= 1
        return True


def test_frames_kept_through_a_stall_keep_their_buffer_time(monkeypatch):
    # The clock was chosen frame by frame: a frame the driver kept while the capture thread
    # was held up 1.5 s (its buffer time right, but over 1 s old when dequeued) was stamped
    # with its receive time, 1.4-1.5 s late. The clock is now decided on the first frames;
    # such a frame keeps its buffer time and is counted as stale.
    from drivers.cameras import v4l2

    capture = StallCapture(frames=12, stall_at=6, stall_s=1.5)
    monkeypatch.setattr(v4l2, "open_capture", lambda settings: capture)
    stamps: list[float] = []
    grabber = v4l2.OpenCVGrabber(
        v4l2.GrabberSettings("/dev/video-x", W, H, "YUYV", 30), lambda f: stamps.append(f.t_s)
    )
    grabber.start()
    deadline = time.monotonic() + 5.0
    while len(stamps) < 12 and time.monotonic() < deadline:
        time.sleep(0.01)
    grabber.stop()
    np.testing.assert_allclose(stamps, capture.stamps_s, rtol=0, atol=1e-9)  # buffer times
    assert grabber.receive_stamped == 0 and grabber.stale_frames >= 1
    assert stamps == sorted(stamps)


def test_a_camera_says_per_eye_how_many_frames_were_stale_or_stamped_on_arrival(monkeypatch):
    from drivers.cameras import v4l2

    captures = {"/dev/video-l": StallCapture(12, 6, 1.2), "/dev/video-r": StallCapture(12, -1, 0)}
    monkeypatch.setattr(v4l2, "open_capture", lambda settings: captures[settings.device])
    cfg = CameraConfig(
        left_device="/dev/video-l", right_device="/dev/video-r",
        width=W, height=H, fps=30, fourcc="YUYV",
    )  # fmt: skip
    cam = V4L2StereoCamera(cfg)
    try:
        deadline = time.monotonic() + 5.0
        while captures["/dev/video-l"].left and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)
        stats = cam.stats()
    finally:
        cam.close()
    assert stats.stale_left >= 1 and stats.stale_right == 0
    assert stats.receive_stamped_left == stats.receive_stamped_right == 0


class UndecodableCapture(ScriptedCapture):
    """A device that delivers buffers that never decode (a garbled or unsupported format)."""

    def __init__(self) -> None:
        super().__init__([0.01] * 1000)

    def retrieve(self) -> tuple[bool, None]:
        time.sleep(0.001)
        return False, None


def _grab_until_error(monkeypatch, capture: ScriptedCapture, fourcc: str):
    """A grabber on `capture` (standing in for /dev/video-x), run until its thread fails (2 s
    at most) and stopped."""
    from drivers.cameras import v4l2

    monkeypatch.setattr(v4l2, "open_capture", lambda settings: capture)
    grabber = v4l2.OpenCVGrabber(v4l2.GrabberSettings("/dev/video-x", W, H, fourcc, 30), print)
    grabber.start()
    deadline = time.monotonic() + 2.0
    while grabber.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    grabber.stop()
    return grabber


def test_frames_that_never_decode_end_the_capture_with_a_clear_error(monkeypatch):
    # Only failed grabs were counted: a device whose every buffer failed to decode streamed
    # nothing and never reported it, so the reader saw only "no stereo pair".

    grabber = _grab_until_error(monkeypatch, UndecodableCapture(), "YUYV")
    assert isinstance(grabber.error, CameraError)
    assert "could not be decoded" in str(grabber.error) and grabber.frames == 0


def test_pairs_lost_to_a_slow_reader_are_counted_in_the_stats(tmp_path):
    # The capture threads never wait for the reader: once `max_pending` pairs are waiting the
    # oldest goes. Those losses were kept in an attribute only, so a run's manifest (built from
    # stats()) said nothing was lost when the tracker was slower than the camera.
    path = tmp_path / "sbs.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"HFYU"), 30, (2 * W, H))
    for k in range(10):
        vw.write(np.full((H, 2 * W, 3), k, np.uint8))
    vw.release()
    cam = V4L2StereoCamera(config(path, None, mode="side_by_side"), api=cv2.CAP_ANY, max_pending=4)
    try:
        deadline = time.monotonic() + 5.0
        while cam.stats().consumer_drops < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cam.stats().consumer_drops == 6
        assert [f.left[0, 0, 0] for f in iter_frames(cam)] == [6, 7, 8, 9]
    finally:
        cam.close()


class StallingSideBySideCapture(ScriptedCapture):
    """A side-by-side device that stalls once (frames lost in the grabber), then runs dry."""

    def __init__(self, frames: int, stall_at: int, stall_s: float) -> None:
        super().__init__([0.005] * frames)
        self.grabs = 0
        self.stall_at, self.stall_s = stall_at, stall_s

    def grab(self) -> bool:
        self.grabs += 1
        if self.grabs == self.stall_at:
            time.sleep(self.stall_s)
        return super().grab()

    def retrieve(self) -> tuple[bool, np.ndarray]:
        return True, np.zeros((H, 2 * W, 3), np.uint8)


def test_side_by_side_mode_counts_the_frames_a_device_drops(monkeypatch):
    # Side-by-side frames bypassed the pairer, so a gap in the device's timestamps (frames the
    # grabber lost) was never counted: the check and the manifests said 0 dropped.
    from drivers.cameras import v4l2

    capture = StallingSideBySideCapture(frames=12, stall_at=6, stall_s=0.2)
    monkeypatch.setattr(v4l2, "open_capture", lambda settings: capture)
    cfg = CameraConfig(
        mode="side_by_side", left_device="/dev/video-x", right_device=None,
        width=W, height=H, fps=30, fourcc="YUYV",
    )  # fmt: skip
    cam = V4L2StereoCamera(cfg)
    try:
        deadline = time.monotonic() + 5.0
        while cam.stats().pairs < 12 and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = cam.stats()
        assert stats.pairs == 12 and stats.unpaired_left == stats.unpaired_right == 0
        assert stats.gap_drops_left >= 1 and stats.gap_drops_right == stats.gap_drops_left
    finally:
        cam.close()


def test_frames_of_another_size_than_the_device_reported_end_the_capture(monkeypatch):
    # Some MJPEG grabbers report the size asked for and deliver another: the frames went on to
    # the tracker, whose stereo calibration was made for the reported size.

    class OtherSize(ScriptedCapture):
        def retrieve(self) -> tuple[bool, np.ndarray]:
            return True, np.zeros((H // 2, W // 2, 3), np.uint8)

    grabber = _grab_until_error(monkeypatch, OtherSize([0.01] * 5), "MJPG")
    assert isinstance(grabber.error, FormatNotSupportedError) and grabber.frames == 0
    assert f"frames are {W // 2}x{H // 2} although the device reported {W}x{H}" in str(
        grabber.error
    )


def test_a_device_whose_buffer_times_are_on_another_clock_is_said_to_be(monkeypatch, caplog):
    # Buffer times on the realtime clock (or zero) fell back to the receive time in silence.
    from drivers.cameras import v4l2

    class WallClock(ScriptedCapture):
        def get(self, prop: int) -> float:
            return time.time() * 1000.0

    monkeypatch.setattr(v4l2, "open_capture", lambda settings: WallClock([0.01] * 8))
    stamps: list[float] = []
    grabber = v4l2.OpenCVGrabber(
        v4l2.GrabberSettings("/dev/video-x", W, H, "YUYV", 30), lambda f: stamps.append(f.t_s)
    )
    with caplog.at_level(logging.WARNING, logger="drivers.cameras.v4l2"):
        grabber.start()
        deadline = time.monotonic() + 2.0
        while len(stamps) < 8 and time.monotonic() < deadline:
            time.sleep(0.01)
        grabber.stop()
    assert grabber.receive_stamped == 8
    warnings = [r for r in caplog.records if "not on this host's monotonic clock" in r.message]
    assert len(warnings) == 1  # once, when the first frames have decided


@pytest.mark.parametrize("raised", [cv2.error("conversion failed"), ValueError("bad shape")])
def test_another_error_in_a_capture_thread_is_a_camera_error(monkeypatch, raised: Exception):
    # A cv2.error or ValueError in a capture thread was raised to the reader as it was: the
    # preflight check, which catches CameraError, crashed instead of failing its line.
    from drivers.cameras import v4l2

    class Failing(ScriptedCapture):
        def retrieve(self) -> tuple[bool, np.ndarray]:
            raise raised

    capture = Failing([0.01] * 5)
    monkeypatch.setattr(v4l2, "open_capture", lambda settings: capture)
    cfg = CameraConfig(
        left_device="/dev/video-x", right_device="/dev/video-y",
        width=W, height=H, fps=30, fourcc="YUYV",
    )  # fmt: skip
    cam = V4L2StereoCamera(cfg)
    try:
        with pytest.raises(CameraError, match=f"/dev/video-.: {type(raised).__name__}") as info:
            cam.read(2.0)
    finally:
        cam.close()
    assert info.value.__cause__ is raised


def test_a_v4l2_grab_waits_a_bounded_time_unless_told_otherwise(monkeypatch):
    # OpenCV's V4L2 grab waits 10 s for a frame unless told otherwise, so a grabber without
    # signal ended the capture (10 failed grabs) after about 100 s.
    from drivers.cameras import v4l2

    name = "OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT"
    monkeypatch.setenv(name, "")  # restored after the test
    monkeypatch.delenv(name)
    settings = v4l2.GrabberSettings("/dev/video-stereotap-absent", W, H, "YUYV", 30)
    with pytest.raises(DeviceMissingError):
        v4l2.open_capture(settings)
    assert os.environ[name] == "1"
    monkeypatch.setenv(name, "4")  # an operator's choice is kept
    with pytest.raises(DeviceMissingError):
        v4l2.open_capture(settings)
    assert os.environ[name] == "4"
