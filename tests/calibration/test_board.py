"""Pattern strings and board geometry."""

from __future__ import annotations

import numpy as np
import pytest

from lab.calibration.board import Board, match_order
from protocol.errors import ConfigError


def test_parse_pattern() -> None:
    b = Board.parse("9x6", 4.0)
    assert b.pattern_size == (9, 6)
    pts = b.object_points()
    assert pts.shape == (54, 3)
    assert np.allclose(pts[1] - pts[0], [4.0, 0, 0])
    assert np.allclose(pts[9] - pts[0], [0, 4.0, 0])
    assert np.allclose(b.centre_mm(), [16.0, 10.0, 0.0])


@pytest.mark.parametrize("pattern", ["9-6", "9x", "ax6", "", "9x6x2"])
def test_bad_pattern_string(pattern: str) -> None:
    with pytest.raises(ConfigError, match="COLSxROWS"):
        Board.parse(pattern, 4.0)


def test_degenerate_pattern_and_square() -> None:
    with pytest.raises(ConfigError, match="inner corners"):
        Board.parse("1x6", 4.0)
    with pytest.raises(ConfigError, match="square"):
        Board.parse("9x6", 0.0)


def test_match_order_flips_reversed_right_view() -> None:
    left = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0]])
    assert np.array_equal(match_order(left, left[::-1] + 0.1), left + 0.1)
    assert np.array_equal(match_order(left, left + 0.1), left + 0.1)
