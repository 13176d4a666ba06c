"""Taking a frame that postdates a move."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from lab.calibration.devices import fresh_frame
from protocol.records import FrameMeta, StereoFrame


class StampedCamera:
    """Hands out pairs stamped 0, 1, 2, ... seconds."""

    def __init__(self) -> None:
        self.reads = 0

    def read(self, timeout_s: float | None = None) -> StereoFrame:
        image = np.zeros((2, 2), np.uint8)
        frame = StereoFrame(
            image, image, FrameMeta(self.reads, float(self.reads), float(self.reads))
        )
        self.reads += 1
        return frame


@pytest.mark.parametrize(("not_before_s", "warned"), [(5.0, False), (30.0, False), (31.0, True)])
def test_fresh_frame_warns_only_when_it_gives_up(
    not_before_s: float, warned: bool, caplog: pytest.LogCaptureFixture
) -> None:
    # the 31st pair (the 30th skipped past) postdating the move is fresh: no warning for it
    with caplog.at_level(logging.WARNING, logger="lab.calibration.devices"):
        frame = fresh_frame(StampedCamera(), not_before_s, max_skip=30)  # type: ignore[arg-type]
    assert frame.meta.t_s == min(not_before_s, 30.0)
    assert ("timestamps stay before" in caplog.text) == warned
