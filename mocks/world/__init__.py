"""The simulated stereo world: scope model, phantoms on the robot flange, renderer and ground truth."""

from mocks.world.config import CheckerboardSpec, LightConfig, MaskConfig, PhantomKind, WorldConfig
from mocks.world.scope import paper_scope_calibration
from mocks.world.truth import WorldTruth
from mocks.world.world import StereoWorld

__all__ = [
    "CheckerboardSpec",
    "LightConfig",
    "MaskConfig",
    "PhantomKind",
    "StereoWorld",
    "WorldConfig",
    "WorldTruth",
    "paper_scope_calibration",
]
