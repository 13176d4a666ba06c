"""The pairer over long runs: free-running sources whose skew creeps, followed without error."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from drivers.cameras import SideFrame, StereoDriftError, StereoPairer

P = 1 / 30
IMG = np.zeros((2, 2, 3), np.uint8)


def feed(pairer: StereoPairer, left_t: np.ndarray, right_t: np.ndarray) -> list:
    """Push both streams in arrival order (by timestamp); returns the pairs."""
    events = sorted(
        [(float(t), 0, k) for k, t in enumerate(left_t)]
        + [(float(t), 1, k) for k, t in enumerate(right_t)]
    )
    out = []
    for t, side, k in events:
        out += pairer.push("left" if side == 0 else "right", SideFrame(t, k, IMG))
    return out


def test_a_30_ppm_drift_is_followed_for_12000_pairs(caplog):
    # Two free-running grabbers 30 ppm apart: the skew creeps 1 us a frame. The offset was
    # learned from the first 30 pairs and never updated: 0.25 period (8.3 ms) from it, after
    # 8,300 pairs (4.6 min), StereoDriftError ended the capture. Now the offset follows.
    rng = np.random.default_rng(1)
    n = 12_000
    t = np.arange(n) * P
    right = 0.004 + t * (1 + 30e-6) + rng.uniform(-0.002, 0.002, n)
    s = StereoPairer(P)
    with caplog.at_level(logging.WARNING, logger="drivers.cameras.pairing"):
        pairs = feed(s, t, right)
    assert len(pairs) == n
    assert all(p.meta.left_seq == p.meta.right_seq for p in pairs)
    stats = s.stats()
    assert stats.learned_offset_s == pytest.approx(0.004, abs=0.0015)
    crept_s = n * P * 30e-6  # 12 ms
    assert stats.drift_s == pytest.approx(crept_s, abs=0.0015)
    assert stats.offset_s == pytest.approx(stats.learned_offset_s + stats.drift_s)
    assert stats.drift_warnings == 1 and stats.slips == 0
    assert stats.unpaired_left == stats.unpaired_right == 0
    warned = [r for r in caplog.records if "crept" in r.getMessage()]
    assert len(warned) == 1  # rate-limited: once in the 6.7 min


@pytest.mark.parametrize(("ppm", "slips"), [(300.0, 3), (-300.0, 3), (1000.0, 12)])
def test_a_drift_of_several_periods_slips_a_frame_each_period(ppm: float, slips: int):
    # 300 ppm over 12,000 pairs: 120 ms, 3.6 periods. Followed without a slip, frame k of one
    # eye would pair with frame k of the other 120 ms apart in time; each period the pairing
    # moves on by a frame instead, so partners stay within 0.6 period of the learned offset.
    # 1000 ppm: 29.97 fps against 30.
    rng = np.random.default_rng(2)
    n = 12_000
    t = np.arange(n) * P
    right = 0.004 + t * (1 + ppm * 1e-6) + rng.uniform(-0.002, 0.002, n)
    s = StereoPairer(P)
    pairs = feed(s, t, right)
    stats = s.stats()
    assert stats.slips == slips
    assert len(pairs) == n - slips
    steps = np.diff([p.meta.right_seq - p.meta.left_seq for p in pairs])
    assert np.count_nonzero(steps) == slips and np.all(np.abs(steps) <= 1)  # one frame a slip
    skew = np.array([p.meta.skew_s for p in pairs])
    assert np.all(np.abs(skew - stats.learned_offset_s) < 0.6 * P + 0.003)
    assert stats.drift_s == pytest.approx(n * P * ppm * 1e-6, abs=0.002)


@pytest.mark.parametrize("jump_periods", [0.3, 3.4])
def test_a_skew_that_jumps_is_no_drift_and_ends_the_capture(jump_periods: float):
    # a creep faster than clocks drift (here a step) is one eye's timestamps jumping
    t = np.arange(200) * P
    right = t + np.where(np.arange(200) < 100, 0.004, 0.004 + jump_periods * P)
    with pytest.raises(StereoDriftError, match="not in step"):
        feed(StereoPairer(P), t, right)


@pytest.mark.parametrize("stalled", ["left", "right"])
def test_an_eye_whose_thread_stalls_comes_back_without_a_drift_error(stalled: str):
    # One eye's capture thread is held up 0.5 s: the driver keeps the 4 frames captured first
    # and drops the rest; the other eye's queue overflows meanwhile. Back, the stalled eye's
    # kept frames are older than the other's queue, and its fresh frames newer than the
    # other's queued heads: those were counted as drift, and 11 in a row ended the capture
    # ("10 frames in a row found no partner ... not in step"). Their partners were dropped.
    n, stall_at, stall_s, buffers = 600, 300, 0.5, 4
    stamps = {"left": np.arange(n) * P, "right": 0.004 + np.arange(n) * P}
    arrivals = []
    for side, t in stamps.items():
        for k, t_s in enumerate(t):
            arrive_s = t_s + 0.005
            if side == stalled and stall_at <= k and t_s < stall_at * P + stall_s:
                if k >= stall_at + buffers:
                    continue  # captured during the stall, no buffer free: dropped
                arrive_s = stall_at * P + stall_s  # dequeued when the thread is back
            arrivals.append((arrive_s, side, k, float(t_s)))
    s = StereoPairer(P)
    pairs = []
    for _, side, k, t_s in sorted(arrivals):
        pairs += s.push(side, SideFrame(t_s, k, IMG))  # type: ignore[arg-type]
    assert all(p.meta.left_seq == p.meta.right_seq for p in pairs)
    dropped = round(stall_s / P) - buffers
    assert len(pairs) >= n - dropped - 8 - 1  # the other eye's overflowed queue
    stats = s.stats()
    assert getattr(stats, f"gap_drops_{stalled}") == dropped


def test_eyes_that_both_deliver_and_never_pair_end_the_capture():
    # one eye stamped on another clock: its frames are never near the other's
    t = np.arange(100) * P
    with pytest.raises(StereoDriftError, match=r"no pair in the last \d+ left and 19 right"):
        feed(StereoPairer(P), t, t + 100.0)
