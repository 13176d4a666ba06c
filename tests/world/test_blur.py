"""The blur's building blocks: the line fill kernel and how many halving passes a motion field needs."""

from __future__ import annotations

import numpy as np
import pytest

from mocks.world.blur import FILL_MAX_PX, FILL_VARIATION_PX, line_kernel, passes_for

SIZE = (1920, 1080)


@pytest.mark.parametrize("span", [(3.3, 1.1), (-0.4, 4.6), (2.5, -2.5), (1.2, 0.0)])
def test_line_kernel_is_a_thin_centred_segment(span: tuple[float, float]) -> None:
    k = line_kernel(np.array(span))
    assert k.shape[0] == k.shape[1] and k.shape[0] % 2 == 1
    assert k.sum() == pytest.approx(1.0, abs=1e-6) and k.min() >= 0
    r = k.shape[0] // 2
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    assert abs((k * xx).sum()) < 1e-6 and abs((k * yy).sum()) < 1e-6
    d = np.array(span) / np.linalg.norm(span)
    along = (k * (xx * d[0] + yy * d[1]) ** 2).sum()
    across = (k * (xx * -d[1] + yy * d[0]) ** 2).sum()
    # A uniform segment of length L has variance L^2 / 12 along it; pixel coverage adds < 1/6 px^2.
    assert along == pytest.approx(np.dot(span, span) / 12, abs=0.2)
    assert across < 0.2
    assert np.count_nonzero(k) <= 2 * np.abs(span).max() + 3  # cost grows with non-zero taps


def test_passes_keep_the_fill_short_and_follow_zoom() -> None:
    shift = np.array([[0.0, 0.0, 16.0], [0.0, 0.0, 9.0]])  # uniform 18.4 px
    length = float(np.hypot(16.0, 9.0))
    p = passes_for(shift, length, SIZE)
    assert length / 2**p <= FILL_MAX_PX < length / 2 ** (p - 1)
    zoom = np.array([[0.01, 0.0, -9.6], [0.0, 0.01, -5.4]])  # 1 % radial, still at the centre
    p_zoom = passes_for(zoom, 11.0, SIZE)
    corner = np.hypot(960, 540) * 0.01
    assert corner / 2**p_zoom <= FILL_VARIATION_PX < corner / 2 ** (p_zoom - 1)
    uniform = np.array([[0.0, 0.0, 11.0], [0.0, 0.0, 0.0]])  # as long, but the same everywhere
    assert p_zoom > passes_for(uniform, 11.0, SIZE)
