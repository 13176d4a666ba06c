"""Build 2D tracking backends by name: "classical" (OpenCV), "cotracker3", or "auto".

CoTracker3 is imported only when asked for (torch is heavy); "auto" uses it when a CUDA device
is present and its weights load, and falls back to the classical backend otherwise, saying so
in the log (CoTracker3 on a CPU is far from real time).
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

from tracking.classical import EpipolarMatcher, LKTracker
from tracking.interfaces import PointTracker, StereoMatcher

log = logging.getLogger(__name__)

BACKENDS: tuple[str, ...] = ("classical", "cotracker3", "auto")
_COTRACKER_MODULE = "tracking.cotracker3.backends"


class BackendUnavailableError(RuntimeError):
    """A named backend cannot be built here (missing module, weights or dependency)."""


def _cotracker(factory: str, options: dict[str, Any]) -> Any:
    try:
        module = importlib.import_module(_COTRACKER_MODULE)
    except ImportError as err:
        raise BackendUnavailableError(f"the cotracker3 backend is not available: {err}") from err
    build = getattr(module, factory, None)
    if build is None:
        raise BackendUnavailableError(f"{_COTRACKER_MODULE} has no {factory}()")
    try:
        return build(**options)
    except (FileNotFoundError, ImportError, OSError) as err:
        raise BackendUnavailableError(f"the cotracker3 backend cannot be built: {err}") from err


def _auto_cotracker(factory: str, options: dict[str, Any]) -> Any:
    try:
        import torch
    except ImportError as err:
        raise BackendUnavailableError(f"torch is not installed: {err}") from err
    if not torch.cuda.is_available():
        raise BackendUnavailableError("no CUDA device for cotracker3")
    return _cotracker(factory, options)


def _check(name: str) -> None:
    if name not in BACKENDS:
        raise ValueError(f"unknown tracking backend {name!r}; choose one of {', '.join(BACKENDS)}")


def make_point_tracker(name: str = "classical", **options: Any) -> PointTracker:
    """A temporal point tracker; `options` go to the backend's constructor."""
    _check(name)
    if name == "classical":
        return LKTracker(**options)
    if name == "cotracker3":
        return _cotracker("make_point_tracker", options)
    try:
        return _auto_cotracker("make_point_tracker", options)
    except BackendUnavailableError as err:
        log.info("auto backend: using classical point tracker (%s)", err)
        return LKTracker()


def make_stereo_matcher(name: str = "classical", **options: Any) -> StereoMatcher:
    """A stereo matcher; `options` go to the backend's constructor."""
    _check(name)
    if name == "classical":
        return EpipolarMatcher(**options)
    if name == "cotracker3":
        return _cotracker("make_stereo_matcher", options)
    try:
        return _auto_cotracker("make_stereo_matcher", options)
    except BackendUnavailableError as err:
        log.info("auto backend: using classical stereo matcher (%s)", err)
        return EpipolarMatcher()
