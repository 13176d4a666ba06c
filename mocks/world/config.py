"""What the simulated world looks like: phantom, seed and the image degradations."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

PhantomKind = Literal["tissue", "print3d", "checkerboard"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CheckerboardSpec(_Strict):
    """A calibration board: inner corners (cols x rows) and the square side in mm."""

    cols: int = Field(default=7, ge=2)
    rows: int = Field(default=5, ge=2)
    square_mm: float = Field(default=3.0, gt=0)


class LightConfig(_Strict):
    """A point light at the scope tip (camera frame), with inverse-square falloff from 100 mm."""

    position_cam_mm: tuple[float, float, float] = (2.25, -2.0, 0.0)
    intensity: float = Field(default=1.0, ge=0)
    ambient: float = Field(default=0.12, ge=0, le=1)
    specular: float = Field(default=1.0, ge=0, description="multiplies the phantom's gloss")
    falloff: bool = True


class MaskConfig(_Strict):
    """A virtual occluder in image pixels: a band along the image border and/or a filled polygon."""

    border_px: int = Field(default=0, ge=0)
    polygon_px: list[tuple[float, float]] | None = None

    @field_validator("polygon_px")
    @classmethod
    def _enough_vertices(
        cls, v: list[tuple[float, float]] | None
    ) -> list[tuple[float, float]] | None:
        if v is not None and len(v) < 3:
            raise ValueError("a polygon needs at least 3 vertices")
        return v


class WorldConfig(_Strict):
    """The simulated scene and sensor; the same config and poses always give the same images."""

    phantom: PhantomKind = "tissue"
    seed: int = 0
    blur: bool = True
    exposure_s: float = Field(default=1.0 / 60.0, ge=0, le=0.5)
    noise_sigma: float = Field(default=2.0, ge=0, description="sensor noise, DN (0..255 scale)")
    vignetting: float = Field(
        default=0.35, ge=0, le=1, description="brightness loss in the corners"
    )
    mask: MaskConfig | None = None
    checkerboard: CheckerboardSpec = Field(default_factory=CheckerboardSpec)
    light: LightConfig = Field(default_factory=LightConfig)
    auto_exposure: bool = Field(
        default=True,
        description="lower the exposure (never raise it) so the image centre does not clip, as "
        "the scope's auto exposure locked on the home view would",
    )
    relief_scale: float = Field(
        default=1.0, ge=0, description="multiplies the phantom's relief height"
    )
    dots_uv_mm: list[tuple[float, float]] = Field(
        default_factory=list, description="small dark dots painted at these phantom-plane points"
    )
    dot_radius_mm: float = Field(default=0.5, gt=0)
