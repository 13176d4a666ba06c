"""Procedural, seeded phantom textures: albedo, relief height and surface finish of each plate.

A phantom lives in its own frame: the plate's base plane is z = 0, u along x and v along y (mm),
centred on the origin; the surface is z = h(u, v) (the relief, towards the camera).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from mocks.world.config import CheckerboardSpec

TEXEL_MM = 0.05  # albedo resolution; one image pixel is ~0.055 mm at 100 mm
RELIEF_TEXEL_MM = 0.25  # the relief is smooth, so it is stored coarser
PLATE_MM = (150.0, 110.0)
BACKGROUND_BGR = (18.0, 16.0, 22.0)


@dataclass(frozen=True)
class Phantom:
    """One plate: albedo (BGRA uint8: 4 channels remap fastest), relief (mm) with its slopes, and how shiny it is."""

    albedo: np.ndarray
    height_mm: np.ndarray
    slope: np.ndarray  # (H, W, 2) float32: dh/du, dh/dv
    size_mm: tuple[float, float]
    specular: float
    shininess: float

    def texel(self, uv_mm: np.ndarray) -> np.ndarray:
        """Albedo texel coordinates (col, row) of phantom-plane points."""
        return uv_mm / TEXEL_MM + self._half(self.albedo, TEXEL_MM)

    def relief_texel(self, uv_mm: np.ndarray) -> np.ndarray:
        """Relief texel coordinates (col, row) of phantom-plane points."""
        return uv_mm / RELIEF_TEXEL_MM + self._half(self.height_mm, RELIEF_TEXEL_MM)

    def _half(self, img: np.ndarray, texel_mm: float) -> np.ndarray:
        # texel j covers u in [j, j+1) * texel - size/2, centred at (j + 0.5) * texel - size/2
        return np.array([self.size_mm[0] / texel_mm - 1.0, self.size_mm[1] / texel_mm - 1.0]) / 2

    def height_at(self, uv_mm: np.ndarray) -> np.ndarray:
        """Relief height (mm) at (N, 2) phantom-plane points, bilinear, 0 outside the plate."""
        cr = self.relief_texel(np.asarray(uv_mm, dtype=float).reshape(-1, 2))
        h, w = self.height_mm.shape
        c0 = np.floor(cr).astype(int)
        f = cr - c0
        out = np.zeros(len(cr))
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
            cx, cy = c0[:, 0] + dx, c0[:, 1] + dy
            inside = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
            wgt = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
            vals = np.zeros(len(cr))
            vals[inside] = self.height_mm[cy[inside], cx[inside]]
            out += wgt * vals
        return out


def _field(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """Smooth unit-variance random field with features of about `scale_px`."""
    h, w = shape
    small = rng.standard_normal((int(h / scale_px) + 4, int(w / scale_px) + 4)).astype(np.float32)
    big = cv2.resize(
        small, (w + int(4 * scale_px), h + int(4 * scale_px)), interpolation=cv2.INTER_CUBIC
    )
    off = int(2 * scale_px)
    out = big[off : off + h, off : off + w]
    return (out - out.mean()) / (out.std() + 1e-6)


def _fbm(
    rng: np.random.Generator, shape: tuple[int, int], scales_px: list[float], gain: float
) -> np.ndarray:
    out = np.zeros(shape, np.float32)
    amp = 1.0
    for s in scales_px:
        out += amp * _field(rng, shape, s)
        amp *= gain
    return out / (out.std() + 1e-6)


def _relief_shape(size_mm: tuple[float, float]) -> tuple[int, int]:
    return round(size_mm[1] / RELIEF_TEXEL_MM), round(size_mm[0] / RELIEF_TEXEL_MM)


def _albedo_shape(size_mm: tuple[float, float]) -> tuple[int, int]:
    return round(size_mm[1] / TEXEL_MM), round(size_mm[0] / TEXEL_MM)


def _uv_grid(shape: tuple[int, int], texel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    h, w = shape
    u = (np.arange(w, dtype=np.float32) + 0.5) * texel_mm - w * texel_mm / 2
    v = (np.arange(h, dtype=np.float32) + 0.5) * texel_mm - h * texel_mm / 2
    return np.meshgrid(u, v)


def _vessels(rng: np.random.Generator, shape: tuple[int, int], n: int) -> np.ndarray:
    """Branching, wandering dark lines (0..1 coverage) drawn as anti-aliased polylines."""
    h, w = shape
    canvas = np.zeros(shape, np.uint8)
    stack = [
        (rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0, 2 * np.pi), rng.uniform(6, 14), 0)
        for _ in range(n)
    ]
    while stack:
        x, y, ang, width, depth = stack.pop()
        pts = [(x, y)]
        for _ in range(int(rng.integers(30, 90))):
            ang += rng.normal(0, 0.18)
            x, y = x + 25 * np.cos(ang), y + 25 * np.sin(ang)
            pts.append((x, y))
            if depth < 2 and rng.random() < 0.04:
                stack.append(
                    (
                        x,
                        y,
                        ang + rng.choice([-1, 1]) * rng.uniform(0.5, 1.1),
                        width * 0.6,
                        depth + 1,
                    )
                )
        poly = np.round(np.array(pts) * 16).astype(np.int32)
        cv2.polylines(canvas, [poly], False, 255, max(1, int(width)), cv2.LINE_AA, shift=4)
    return cv2.GaussianBlur(canvas, (0, 0), 1.5).astype(np.float32) / 255.0


def _slope(height: np.ndarray) -> np.ndarray:
    gx = cv2.Sobel(height, cv2.CV_32F, 1, 0, ksize=3, scale=1 / (8 * RELIEF_TEXEL_MM))
    gy = cv2.Sobel(height, cv2.CV_32F, 0, 1, ksize=3, scale=1 / (8 * RELIEF_TEXEL_MM))
    return np.dstack([gx, gy])


def _tissue(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Chicken-breast-like: pink muscle with wavy fibres, darker patches, vessels, pale fascia."""
    shape = _albedo_shape(PLATE_MM)
    h, w = shape
    # Fibres: noise stretched along one direction, bent by a slow displacement field.
    fib_small = rng.standard_normal((h // 6, w // 120 + 2)).astype(np.float32)
    fibres = cv2.resize(fib_small, (w, h), interpolation=cv2.INTER_CUBIC)
    dx = 60 * _field(rng, shape, 400)
    dy = 25 * _field(rng, shape, 300)
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    fibres = cv2.remap(fibres, gx + dx, gy + dy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    fibres /= fibres.std() + 1e-6
    blotch = _fbm(rng, shape, [500, 180, 60], 0.6)
    grain = _fbm(rng, shape, [12, 4, 1.5], 0.7)
    fascia = np.clip(_fbm(rng, shape, [250, 80], 0.5) - 1.2, 0, None)
    vessels = _vessels(rng, shape, 7)
    base = np.array([118, 128, 205], np.float32)  # BGR pale pink
    dark = np.array([70, 62, 150], np.float32)  # deeper red
    t = np.clip(0.5 + 0.22 * blotch + 0.12 * fibres, 0, 1)[..., None]
    albedo = base * (1 - t) + dark * t
    albedo += (6.0 * grain + 5.0 * fibres)[..., None]
    albedo += (fascia[..., None] * np.array([70, 85, 60], np.float32)).clip(0, 70)
    albedo = albedo * (1 - 0.65 * vessels[..., None]) + np.array([40, 30, 110], np.float32) * (
        0.65 * vessels[..., None]
    )
    rshape = _relief_shape(PLATE_MM)
    u, v = _uv_grid(rshape, RELIEF_TEXEL_MM)
    dome = 2.5 * np.exp(-(u**2 / (2 * 45.0**2) + v**2 / (2 * 35.0**2)))
    height = dome + 0.45 * _fbm(rng, rshape, [60, 24, 10], 0.5)
    return albedo, height.astype(np.float32), 0.35, 18.0


def _print3d(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float, float]:
    """White PLA print: faint layer lines, randomly placed bumps, ridges and pits with strong gloss."""
    shape = _albedo_shape(PLATE_MM)
    u, v = _uv_grid(shape, TEXEL_MM)
    lines = np.sin(2 * np.pi * (u * np.cos(0.3) + v * np.sin(0.3)) / 0.4)
    albedo = np.empty((*shape, 3), np.float32)
    albedo[:] = np.array([214, 220, 224], np.float32)
    albedo += (3.0 * lines + 2.0 * _fbm(rng, shape, [300, 40], 0.5))[..., None]
    rshape = _relief_shape(PLATE_MM)
    ru, rv = _uv_grid(rshape, RELIEF_TEXEL_MM)
    height = np.zeros(rshape, np.float32)
    for _ in range(160):
        cu, cv_ = rng.uniform(-75, 75), rng.uniform(-55, 55)
        sigma = rng.uniform(1.5, 6.0)
        height += rng.uniform(-1.5, 2.5) * np.exp(
            -((ru - cu) ** 2 + (rv - cv_) ** 2) / (2 * sigma**2)
        )
    ridges = np.zeros(rshape, np.uint8)
    for _ in range(30):
        p0 = (int(rng.uniform(0, rshape[1])), int(rng.uniform(0, rshape[0])))
        p1 = (int(p0[0] + rng.normal(0, 120)), int(p0[1] + rng.normal(0, 120)))
        cv2.line(ridges, p0, p1, 255, int(rng.integers(3, 8)), cv2.LINE_AA)
    height += 1.2 * cv2.GaussianBlur(ridges.astype(np.float32) / 255.0, (0, 0), 4.0)
    height = cv2.GaussianBlur(height, (0, 0), 1.5)
    return albedo, height, 0.5, 60.0


def _checkerboard(
    spec: CheckerboardSpec,
) -> tuple[np.ndarray, np.ndarray, float, float, tuple[float, float]]:
    """A matte board of (cols+1) x (rows+1) squares on a white plate, corners exactly on the grid."""
    sq = spec.square_mm
    size = ((spec.cols + 1 + 4) * sq, (spec.rows + 1 + 4) * sq)
    shape = _albedo_shape(size)
    u, v = _uv_grid(shape, TEXEL_MM)
    # Shift so inner corners sit at (j - (cols-1)/2) * sq; a square wave of period 2 sq flips at corners.
    su = _signed(u + (spec.cols - 1) / 2 * sq, sq)
    sv = _signed(v + (spec.rows - 1) / 2 * sq, sq)
    inside = (np.abs(u) < (spec.cols + 1) / 2 * sq) & (np.abs(v) < (spec.rows + 1) / 2 * sq)
    inside_f = cv2.GaussianBlur(inside.astype(np.float32), (3, 3), 0)
    val = 0.5 - 0.5 * su * sv  # corner (0, 0)'s upper-left square is black
    grey = 225.0 - 197.0 * (1.0 - val) * inside_f
    albedo = np.repeat(grey[..., None], 3, axis=2).astype(np.float32)
    height = np.zeros(_relief_shape(size), np.float32)
    return albedo, height, 0.05, 8.0, size


def _signed(x: np.ndarray, square: float) -> np.ndarray:
    """Box-filtered +-1 square wave: +1 on [0, square), -1 on [square, 2 square), per texel."""

    def ramp(t: np.ndarray) -> np.ndarray:  # integral of the wave from 0 to t
        k = np.floor(t / square)
        r = t - k * square
        return np.where(k % 2 == 0, r, square - r)

    return (ramp(x + TEXEL_MM / 2) - ramp(x - TEXEL_MM / 2)) / TEXEL_MM


def _paint_dots(
    albedo: np.ndarray,
    size_mm: tuple[float, float],
    dots_uv_mm: tuple[tuple[float, float], ...],
    radius_mm: float,
) -> None:
    """Dark round dots with exact (supersampled) coverage at the given plane points."""
    h, w = albedo.shape[:2]
    ss = 4
    for du, dv in dots_uv_mm:
        c0 = int(np.floor((du - radius_mm + size_mm[0] / 2) / TEXEL_MM)) - 1
        c1 = int(np.ceil((du + radius_mm + size_mm[0] / 2) / TEXEL_MM)) + 1
        r0 = int(np.floor((dv - radius_mm + size_mm[1] / 2) / TEXEL_MM)) - 1
        r1 = int(np.ceil((dv + radius_mm + size_mm[1] / 2) / TEXEL_MM)) + 1
        c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w), min(r1, h)
        if c1 <= c0 or r1 <= r0:
            continue
        sub = (np.arange(ss) + 0.5) / ss
        cu = (np.arange(c0, c1)[:, None] + sub[None]).ravel() * TEXEL_MM - size_mm[0] / 2
        cv_ = (np.arange(r0, r1)[:, None] + sub[None]).ravel() * TEXEL_MM - size_mm[1] / 2
        inside = ((cu[None] - du) ** 2 + (cv_[:, None] - dv) ** 2) <= radius_mm**2
        cov = inside.reshape(r1 - r0, ss, c1 - c0, ss).mean(axis=(1, 3))[..., None]
        albedo[r0:r1, c0:c1] = albedo[r0:r1, c0:c1] * (1 - cov) + 25.0 * cov


@lru_cache(maxsize=4)
def build_phantom(
    kind: str,
    seed: int,
    relief_scale: float,
    checkerboard: CheckerboardSpec,
    dots_uv_mm: tuple[tuple[float, float], ...],
    dot_radius_mm: float,
) -> Phantom:
    """Make (and cache) the phantom; the same arguments always give the same arrays."""
    rng = np.random.default_rng(seed)
    size = PLATE_MM
    if kind == "tissue":
        albedo, height, ks, shin = _tissue(rng)
    elif kind == "print3d":
        albedo, height, ks, shin = _print3d(rng)
    elif kind == "checkerboard":
        albedo, height, ks, shin, size = _checkerboard(checkerboard)
    else:
        raise ValueError(f"unknown phantom {kind!r}")
    _paint_dots(albedo, size, dots_uv_mm, dot_radius_mm)
    height = (height * relief_scale).astype(np.float32)
    albedo_u8 = cv2.cvtColor(np.clip(albedo + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_BGR2BGRA)
    for arr in (albedo_u8, height):
        arr.setflags(write=False)
    slope = _slope(height)
    slope.setflags(write=False)
    return Phantom(albedo_u8, height, slope, size, ks, shin)
