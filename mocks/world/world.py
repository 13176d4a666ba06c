"""The simulated stereo world: a phantom on the robot flange seen by the fixed stereo laparoscope."""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from typing import NamedTuple

import cv2
import numpy as np

from mocks.world.blur import (
    MAX_PASSES,
    MIN_BLUR_PX,
    first_instant,
    fit_affine_flow,
    motion_blur,
    passes_for,
)
from mocks.world.config import WorldConfig
from mocks.world.eye import Eye
from mocks.world.phantoms import (
    BACKGROUND_BGR,
    RELIEF_TEXEL_MM,
    TEXEL_MM,
    Phantom,
    build_phantom,
)
from mocks.world.scope import paper_scope_calibration
from mocks.world.sensor import Sensor, mask_image
from mocks.world.truth import WorldTruth, default_truth, home_pose
from protocol.calibration import StereoCalibration
from protocol.pose import Pose

log = logging.getLogger(__name__)

NEWTON_STEPS = 4
REFERENCE_DISTANCE_MM = 100.0
AE_TARGET_DN = 235.0  # auto exposure keeps the image centre's bright end below this
GAIN_SCALE = 128.0  # shading gain is carried as uint8 / GAIN_SCALE (up to 2x, steps of 0.8 %)
MOTION_SUBSAMPLE = 3  # every 3rd coarse ray along each axis estimates the motion over the exposure


class _Exposure(NamedTuple):
    """Phantom poses (4x4, camera frame) at an exposure's start and end, and at each instant
    (indexed by the number of blur passes) that the blur's first sub-exposure may take."""

    T_start: np.ndarray
    T_end: np.ndarray
    T_first: tuple[np.ndarray, ...]


class Hits(NamedTuple):
    """Ray/surface intersections on a ray grid (phantom frame, mm), each a (gh, gw) float32 array."""

    u: np.ndarray
    v: np.ndarray
    h: np.ndarray  # relief height at (u, v)
    hu: np.ndarray  # dh/du
    hv: np.ndarray  # dh/dv
    origin: np.ndarray  # the rays' common origin (3,)
    ok: np.ndarray  # bool: the ray meets the surface from the front


class StereoWorld:
    """Renders raw (distorted) BGR stereo pairs of the phantom at any flange pose, with ground truth.

    The camera frame is the left optical frame. The phantom surface is a height field over its plate
    and every ray is intersected with it, so disparity follows the relief.
    """

    def __init__(self, config: WorldConfig | None = None):
        self.config = config or WorldConfig()
        self.calibration: StereoCalibration = paper_scope_calibration()
        self.truth: WorldTruth = default_truth()
        self.home_pose: Pose = home_pose()
        cfg = self.config
        self.phantom: Phantom = build_phantom(
            cfg.phantom, cfg.seed, cfg.relief_scale, cfg.checkerboard,
            tuple(tuple(p) for p in cfg.dots_uv_mm), cfg.dot_radius_mm,
        )  # fmt: skip
        a = self.calibration.arrays()
        size = tuple(int(v) for v in self.calibration.image_size)
        self.eyes = (
            Eye(a["K1"], a["D1"], np.eye(3), np.zeros(3), size),
            Eye(a["K2"], a["D2"], a["R"], a["T"], size),
        )
        self._T_cam_robot = np.linalg.inv(self.truth.T_robot_cam)
        keep = mask_image(cfg.mask, size)
        sensor = Sensor(cfg.noise_sigma, keep, size, cfg.seed)
        self._sensors = (sensor, sensor)
        ph = self.phantom
        self._tex_offset = ph.texel(np.zeros(2)).astype(np.float32)
        self._relief_offset = ph.relief_texel(np.zeros(2)).astype(np.float32)
        # height and slopes packed in 4 channels: cv2.remap samples 4-channel float maps fastest
        self._relief = np.dstack([ph.height_mm, ph.slope, np.zeros_like(ph.height_mm)])
        self._flat = not np.any(ph.height_mm)
        self._vignette = tuple(1.0 - np.float32(cfg.vignetting) * e.radius**2 for e in self.eyes)
        self._exposure_gain = 1.0
        if cfg.auto_exposure:
            self._exposure_gain = self._lock_exposure()

    @property
    def exposure_gain(self) -> float:
        """The exposure the auto exposure locked (1.0: the light as configured)."""
        return self._exposure_gain

    def _lock_exposure(self, target_dn: float = AE_TARGET_DN, steps: int = 6) -> float:
        """The scope's auto exposure, locked on the home view before the session: the gain (<= 1)
        that keeps the bright end (99th percentile) of the image centre below `target_dn`."""
        T_home = self.T_cam_phantom(self.home_pose)
        gain = 1.0
        for _ in range(steps):
            self._exposure_gain = gain
            grey = cv2.cvtColor(self._shade(0, T_home), cv2.COLOR_BGRA2GRAY)
            h, w = grey.shape
            bright = float(np.percentile(grey[h // 3 : 2 * h // 3, w // 3 : 2 * w // 3], 99))
            if bright <= target_dn:
                break
            gain *= 0.7 if bright >= 254 else target_dn / bright
        log.debug("auto exposure locked at gain %.3f", gain)
        return gain

    # ---- ground truth ------------------------------------------------------------------------
    def T_cam_phantom(self, pose: Pose) -> np.ndarray:
        """4x4 phantom -> camera transform at a flange pose (ground truth)."""
        return self._T_cam_robot @ pose.matrix() @ self.truth.T_flange_phantom

    def surface_points_cam(self, pose: Pose, uv_mm: np.ndarray) -> np.ndarray:
        """Camera-frame 3D (mm) of surface points at phantom-plane coordinates (N, 2), relief included."""
        uv = np.asarray(uv_mm, dtype=float).reshape(-1, 2)
        pts = np.column_stack([uv, self.phantom.height_at(uv)])
        T = self.T_cam_phantom(pose)
        return pts @ T[:3, :3].T + T[:3, 3]

    def target_cam_mm(self, pose: Pose) -> np.ndarray:
        """Camera-frame 3D of the target: the surface point at the phantom centre."""
        return self.surface_points_cam(pose, np.zeros((1, 2)))[0]

    def board_corners_uv_mm(self) -> np.ndarray:
        """Inner corners of the checkerboard in the plate plane, OpenCV order (row by row, u fastest).

        Rows run along -v so that the board frame (u, -v, -normal) is OpenCV's (z into the board);
        the board is symmetric, so a detector may also return this order reversed.
        """
        spec = self.config.checkerboard
        j, i = np.meshgrid(np.arange(spec.cols), np.arange(spec.rows))
        u = (j.ravel() - (spec.cols - 1) / 2) * spec.square_mm
        v = -(i.ravel() - (spec.rows - 1) / 2) * spec.square_mm
        return np.column_stack([u, v])

    def board_corners_cam(self, pose: Pose) -> np.ndarray:
        """Checkerboard inner corners (N, 3) in the camera frame, OpenCV order."""
        if self.config.phantom != "checkerboard":
            raise ValueError("board_corners_cam needs the checkerboard phantom")
        return self.surface_points_cam(pose, self.board_corners_uv_mm())

    # ---- rendering ---------------------------------------------------------------------------
    def render_static(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """A pair at a still pose (no motion, so no blur)."""
        return self.render(lambda _t: pose, 0.0)

    def render(
        self, pose_at: Callable[[float], Pose], t_s: float, t_right_s: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Left and right raw BGR uint8 images of exposures centred on `t_s` (and `t_right_s`
        for the right eye when the eyes are not exposed together).

        `pose_at` gives the flange pose (robot base frame) at a host time; with blur on, the frame
        integrates the motion it describes over the exposure. Poses are read here, in the caller's
        thread; the right eye renders on a worker thread (OpenCV and numpy release the GIL).
        """
        t_right_s = t_s if t_right_s is None else t_right_s
        left_view = self._exposure(pose_at, t_s)
        right_view = left_view if t_right_s == t_s else self._exposure(pose_at, t_right_s)
        right = _eye_pool().submit(self._render_eye, t_right_s, 1, *right_view)
        left = self._render_eye(t_s, 0, *left_view)
        return left, right.result()

    def _exposure(
        self, pose_at: Callable[[float], Pose], t_s: float
    ) -> tuple[np.ndarray, _Exposure | None]:
        """The phantom's pose mid-exposure and, with blur on, the poses the blur integrates."""
        exp = self.config.exposure_s
        t0 = t_s - exp / 2
        T_mid = self.T_cam_phantom(pose_at(t_s))
        if not (self.config.blur and exp > 0):
            return T_mid, None
        # every instant an eye may start its blur at, so the workers need not call pose_at
        T_firsts = tuple(
            self.T_cam_phantom(pose_at(t0 + exp * first_instant(p))) for p in range(MAX_PASSES + 1)
        )
        motion = _Exposure(
            self.T_cam_phantom(pose_at(t0)), self.T_cam_phantom(pose_at(t0 + exp)), T_firsts
        )
        return T_mid, motion

    def _render_eye(
        self, t_s: float, side: int, T_mid: np.ndarray, motion: _Exposure | None
    ) -> np.ndarray:
        """One eye's sensor image: shaded frame, motion blur, then noise and mask."""
        eye = self.eyes[side]
        flow, passes = None, 0
        if motion is not None:
            flow, motion_px = self._motion(eye, T_mid, motion.T_start, motion.T_end)
            if motion_px > MIN_BLUR_PX:
                passes = passes_for(flow, motion_px, eye.size)
            else:
                flow = None
        image = self._shade(side, T_mid if flow is None else motion.T_first[passes])
        if flow is not None:
            w, h = eye.size
            image = motion_blur(image, flow, passes, np.array([w / 2, h / 2]))
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        return self._sensors[side].apply(image, self._frame_seed(t_s, side))

    def _frame_seed(self, t_s: float, side: int) -> int:
        key = f"{self.config.seed}:{round(t_s * 1e6)}:{side}".encode()
        return int.from_bytes(hashlib.blake2b(key, digest_size=4).digest(), "little")

    def _intersect(self, rays: np.ndarray, centre: np.ndarray, T_cam_phantom: np.ndarray) -> Hits:
        """Where a 2D grid of rays (gh, gw, 3) meets the surface, in the phantom frame.

        Newton's method on the ray parameter from the base plane: one cv2.remap of the packed relief
        per step gives the height and its slopes; the relief is smooth, so NEWTON_STEPS converge to
        ~1e-5 mm. Each quantity is its own contiguous (gh, gw) float32 array.
        """
        R, t = T_cam_phantom[:3, :3], T_cam_phantom[:3, 3]
        origin = R.T @ (centre - t)
        du, dv, dz = cv2.split(rays @ R.astype(np.float32))  # R^T d per ray
        facing = dz < -1e-6
        dz[~facing] = -1e-6
        oz = np.float32(origin[2])
        s = -oz / dz
        if self._flat:
            h = hu = hv = np.zeros_like(s)
        else:
            # relief texel (column, row) of the ray point at parameter s: s * (su, sv) + (cu, cv_)
            cu, cv_ = (origin[:2] / RELIEF_TEXEL_MM + self._relief_offset).astype(np.float32)
            su, sv = du / np.float32(RELIEF_TEXEL_MM), dv / np.float32(RELIEF_TEXEL_MM)
            half_dz = dz * np.float32(0.5)
            for _ in range(NEWTON_STEPS):
                h, hu, hv = self._relief_at(s * su + cu, s * sv + cv_)
                g = s * dz
                g += oz - h
                dg = hu * du
                dg += hv * dv
                np.subtract(dz, dg, out=dg)
                np.minimum(dg, half_dz, out=dg)
                g /= dg
                s -= g
            h, hu, hv = self._relief_at(s * su + cu, s * sv + cv_)
        u = s * du + np.float32(origin[0])
        v = s * dv + np.float32(origin[1])
        return Hits(u, v, h, hu, hv, origin, facing & (s > 0))

    def _relief_at(
        self, col: np.ndarray, row: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bilinear height, dh/du and dh/dv at relief texel coordinates (0 off the plate)."""
        rel = cv2.remap(self._relief, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        h, hu, hv, _ = cv2.split(rel)
        return h, hu, hv

    def _shade(self, side: int, T_cam_phantom: np.ndarray) -> np.ndarray:
        """Sharp shaded BGRA frame of one eye at one pose (before blur and sensor effects).

        Lighting is evaluated on the coarse grid in float32 and upsampled as uint8 gain and
        highlight; the albedo is looked up once per full-resolution pixel with cv2.remap.
        """
        eye = self.eyes[side]
        hit = self._intersect(eye.rays, eye.centre, T_cam_phantom)
        ph, light = self.phantom, self.config.light
        pu, pv, pz = hit.u, hit.v, hit.h
        # unit normal (-dh/du, -dh/dv, 1) / n
        inv_n = 1.0 / np.sqrt(hit.hu * hit.hu + hit.hv * hit.hv + 1.0)
        nx, ny = -hit.hu * inv_n, -hit.hv * inv_n
        R, t = T_cam_phantom[:3, :3], T_cam_phantom[:3, 3]
        lp = (R.T @ (np.asarray(light.position_cam_mm) - t)).astype(np.float32)
        lx, ly, lz = lp[0] - pu, lp[1] - pv, lp[2] - pz
        dist2 = lx * lx + ly * ly + lz * lz
        inv_d = 1.0 / np.sqrt(dist2)
        lx, ly, lz = lx * inv_d, ly * inv_d, lz * inv_d
        o = hit.origin.astype(np.float32)
        vx, vy, vz = o[0] - pu, o[1] - pv, o[2] - pz
        inv_v = 1.0 / np.sqrt(vx * vx + vy * vy + vz * vz)
        bx, by, bz = lx + vx * inv_v, ly + vy * inv_v, lz + vz * inv_v  # half vector
        inv_b = 1.0 / np.sqrt(bx * bx + by * by + bz * bz)
        diffuse = np.maximum(nx * lx + ny * ly + inv_n * lz, 0.0)
        spec = np.maximum((nx * bx + ny * by + inv_n * bz) * inv_b, 0.0) ** ph.shininess
        energy = self._vignette[side] * hit.ok
        if light.falloff:
            energy = energy * (REFERENCE_DISTANCE_MM**2 / dist2)
        energy *= np.float32(light.intensity * self._exposure_gain)
        gain = energy * (light.ambient + (1 - light.ambient) * diffuse)
        gloss = np.float32(light.specular * ph.specular * 255.0)
        shade = np.empty((*pu.shape, 2), np.uint8)
        shade[..., 0] = np.clip(gain * GAIN_SCALE + 0.5, 0, 255)
        shade[..., 1] = np.clip(energy * spec * gloss + 0.5, 0, 255)
        tex_col = eye.upsample(pu * np.float32(1.0 / TEXEL_MM) + self._tex_offset[0])
        tex_row = eye.upsample(pv * np.float32(1.0 / TEXEL_MM) + self._tex_offset[1])
        image = cv2.remap(
            ph.albedo, tex_col, tex_row, cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=(*BACKGROUND_BGR, 0),
        )  # fmt: skip
        gain_full, spec_full = cv2.split(eye.upsample(shade))
        image = cv2.multiply(
            image, cv2.cvtColor(gain_full, cv2.COLOR_GRAY2BGRA), scale=1.0 / GAIN_SCALE
        )
        return cv2.add(image, cv2.cvtColor(spec_full, cv2.COLOR_GRAY2BGRA))

    def _motion(
        self, eye: Eye, T_mid: np.ndarray, T_start: np.ndarray, T_end: np.ndarray
    ) -> tuple[np.ndarray, float]:
        """Affine fit of the image motion over the exposure, and its largest length (px).

        The surface seen at mid-exposure on a sparse subset of the coarse rays, projected at the
        exposure's start and end.
        """
        sub = (slice(None, None, MOTION_SUBSAMPLE), slice(None, None, MOTION_SUBSAMPLE))
        hit = self._intersect(eye.rays[sub], eye.centre, T_mid)
        pts = np.column_stack([hit.u.ravel(), hit.v.ravel(), hit.h.ravel()]).astype(float)
        ends = [eye.project(pts @ T[:3, :3].T + T[:3, 3]) for T in (T_start, T_end)]
        flow = ends[1] - ends[0]
        px = eye.grid_px[sub].reshape(-1, 2)
        ok = hit.ok.ravel()
        use = ok if ok.sum() >= 3 else np.ones(len(ok), bool)
        return fit_affine_flow(px[use], flow[use]), float(np.max(np.linalg.norm(flow[use], axis=1)))


@lru_cache(maxsize=1)
def _eye_pool() -> ThreadPoolExecutor:
    """Worker threads shared by all worlds for rendering the second eye."""
    return ThreadPoolExecutor(max_workers=2, thread_name_prefix="world-eye")


os.register_at_fork(after_in_child=_eye_pool.cache_clear)  # a forked child has none of the threads
