"""Where the CoTracker3 parity fixtures live and how outputs are compared with them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures" / "cotracker3"
COORD_TOL_PX = 1e-4  # coordinates, pixels
PROB_TOL = 1e-5  # visibility / confidence probabilities


def max_diff(a: torch.Tensor | np.ndarray, b: np.ndarray) -> float:
    a_np = a.detach().double().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    assert a_np.shape == b.shape, f"shape {a_np.shape} != {b.shape}"
    return float(np.abs(a_np - b.astype(np.float64)).max())


def assert_tracks(coords, vis, conf, case, prefix, coord_tol=COORD_TOL_PX, prob_tol=PROB_TOL):
    """Compare model outputs with the fixture arrays ``{prefix}coords|vis|conf``."""
    dc = max_diff(coords, case[f"{prefix}coords"])
    dv = max_diff(vis, case[f"{prefix}vis"])
    df = max_diff(conf, case[f"{prefix}conf"])
    assert dc <= coord_tol, f"{prefix}coords max diff {dc:.3g} px"
    assert dv <= prob_tol, f"{prefix}vis max diff {dv:.3g}"
    assert df <= prob_tol, f"{prefix}conf max diff {df:.3g}"


def stitch(history: tuple[torch.Tensor, ...] | None, window: tuple[torch.Tensor, ...], start: int):
    """The whole history after a window: frames before ``start`` (final) from ``history``,
    the rest from the window's outputs, which begin at frame ``start``."""
    if history is None:
        assert start == 0
        return tuple(window)
    return tuple(torch.cat([h[:, :start], w], dim=1) for h, w in zip(history, window, strict=True))
