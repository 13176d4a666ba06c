"""The simulated stereo world: a phantom on the robot flange seen by the fixed stereo laparoscope."""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import cv2
import numpy as np

from mocks.world.blur import MIN_BLUR_PX, first_instant, fit_affine_flow, motion_blur, passes_for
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
GAIN_SCALE = 128.0  # shading gain is carried as uint8 / GAIN_SCALE (up to 2x, steps of 0.8 %)
MOTION_SUBSAMPLE = 3  # every 3rd coarse ray along each axis estimates the motion over the exposure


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

    def render(self, pose_at: Callable[[float], Pose], t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Left and right raw BGR uint8 images of an exposure centred on `t_s`.

        `pose_at` gives the flange pose (robot base frame) at a host time; with blur on, the frame
        integrates the motion it describes over the exposure. Poses are read here, in the caller's
        thread; the right eye renders on a worker thread (OpenCV and numpy release the GIL).
        """
        exp = self.config.exposure_s
        t0, t1 = t_s - exp / 2, t_s + exp / 2
        blur = self.config.blur and exp > 0
        if blur:
            T_start, T_end = self.T_cam_phantom(pose_at(t0)), self.T_cam_phantom(pose_at(t1))
            T_mid = self.T_cam_phantom(pose_at(t_s))
        jobs = []
        for side, eye in enumerate(self.eyes):
            passes, flow_affine = 0, None
            if blur:
                flow_affine, motion_px = self._motion(eye, T_mid, T_start, T_end)
                if motion_px <= MIN_BLUR_PX:
                    flow_affine = None
                else:
                    passes = passes_for(flow_affine, motion_px, eye.size)
            t_first = t0 + exp * first_instant(passes) if flow_affine is not None else t_s
            jobs.append((side, self.T_cam_phantom(pose_at(t_first)), flow_affine, passes))
        right = _eye_pool().submit(self._render_eye, t_s, *jobs[1])
        left = self._render_eye(t_s, *jobs[0])
        return left, right.result()

    def _render_eye(
        self, t_s: float, side: int, T_cam_phantom: np.ndarray, flow: np.ndarray | None, passes: int
    ) -> np.ndarray:
        """One eye's sensor image: shaded frame, motion blur, then noise and mask."""
        eye = self.eyes[side]
        image = self._shade(side, T_cam_phantom)
        if flow is not None:
            w, h = eye.size
            image = motion_blur(image, flow, passes, np.array([w / 2, h / 2]))
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        return self._sensors[side].apply(image, self._frame_seed(t_s, side))

    def _frame_seed(self, t_s: float, side: int) -> int:
        key = f"{self.config.seed}:{round(t_s * 1e6)}:{side}".encode()
        return int.from_bytes(hashlib.blake2b(key, digest_size=4).digest(), "little")

    def _intersect(
        self, rays: np.ndarray, centre: np.ndarray, T_cam_phantom: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Where a 2D grid of rays (gh, gw, 3) meets the surface, in the phantom frame.

        Returns the hit points' plane coordinates uv (gh, gw, 2) mm, the relief there (gh, gw, 3:
        height, dh/du, dh/dv), the ray origin and which rays hit. Newton's method on the ray
        parameter from the base plane: one cv2.remap of the packed relief per step gives the height
        and its slope; the relief is smooth, so NEWTON_STEPS converge to well below 1e-4 mm.
        """
        R, t = T_cam_phantom[:3, :3], T_cam_phantom[:3, 3]
        origin = R.T @ (centre - t)
        dirs = rays @ R.astype(np.float32)  # R^T d per ray
        dz = dirs[..., 2]
        facing = dz < -1e-6
        dz = np.where(facing, dz, np.float32(-1e-6))
        oz = np.float32(origin[2])
        s = -oz / dz
        # relief texel of the point at ray parameter s: s * step + base
        step = dirs[..., :2] / np.float32(RELIEF_TEXEL_MM)
        base = (origin[:2] / RELIEF_TEXEL_MM + self._relief_offset).astype(np.float32)
        if self._flat:
            relief = np.zeros((*dz.shape, 3), np.float32)
        else:
            for _ in range(NEWTON_STEPS):
                relief = self._relief_at(s[..., None] * step + base)
                g = oz + s * dz - relief[..., 0]
                dg = dz - relief[..., 1] * dirs[..., 0] - relief[..., 2] * dirs[..., 1]
                s = s - g / np.minimum(dg, np.float32(0.5) * dz)
            relief = self._relief_at(s[..., None] * step + base)
        uv = origin[:2].astype(np.float32) + s[..., None] * dirs[..., :2]
        return uv, relief, origin, facing & (s > 0)

    def _relief_at(self, texel_map: np.ndarray) -> np.ndarray:
        """Bilinear (height, dh/du, dh/dv) at a 2D map of relief texel coordinates (0 off the plate)."""
        return cv2.remap(
            self._relief, texel_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        )

    def _shade(self, side: int, T_cam_phantom: np.ndarray) -> np.ndarray:
        """Sharp shaded BGRA frame of one eye at one pose (before blur and sensor effects).

        Lighting is evaluated on the coarse grid in float32 and upsampled as uint8 gain and
        highlight; the albedo is looked up once per full-resolution pixel with cv2.remap.
        """
        eye = self.eyes[side]
        uv, relief, origin, ok = self._intersect(eye.rays, eye.centre, T_cam_phantom)
        ph, light = self.phantom, self.config.light
        hu, hv, hz = uv[..., 0], uv[..., 1], relief[..., 0]
        # unit normal (-dh/du, -dh/dv, 1) / n
        inv_n = 1.0 / np.sqrt(relief[..., 1] ** 2 + relief[..., 2] ** 2 + 1.0)
        nx, ny = -relief[..., 1] * inv_n, -relief[..., 2] * inv_n
        R, t = T_cam_phantom[:3, :3], T_cam_phantom[:3, 3]
        lp = (R.T @ (np.asarray(light.position_cam_mm) - t)).astype(np.float32)
        lx, ly, lz = lp[0] - hu, lp[1] - hv, lp[2] - hz
        dist2 = lx * lx + ly * ly + lz * lz
        inv_d = 1.0 / np.sqrt(dist2)
        lx, ly, lz = lx * inv_d, ly * inv_d, lz * inv_d
        o = origin.astype(np.float32)
        vx, vy, vz = o[0] - hu, o[1] - hv, o[2] - hz
        inv_v = 1.0 / np.sqrt(vx * vx + vy * vy + vz * vz)
        hx, hy, hz_ = lx + vx * inv_v, ly + vy * inv_v, lz + vz * inv_v
        inv_h = 1.0 / np.sqrt(hx * hx + hy * hy + hz_ * hz_)
        diffuse = np.maximum(nx * lx + ny * ly + inv_n * lz, 0.0)
        spec = np.maximum((nx * hx + ny * hy + inv_n * hz_) * inv_h, 0.0) ** ph.shininess
        energy = self._vignette[side] * ok
        if light.falloff:
            energy = energy * (REFERENCE_DISTANCE_MM**2 / dist2)
        energy *= np.float32(light.intensity)
        gain = energy * (light.ambient + (1 - light.ambient) * diffuse)
        gloss = np.float32(light.specular * ph.specular * 255.0)
        shade = np.empty((*uv.shape[:2], 2), np.uint8)
        shade[..., 0] = np.clip(gain * GAIN_SCALE + 0.5, 0, 255)
        shade[..., 1] = np.clip(energy * spec * gloss + 0.5, 0, 255)
        tex_map = uv * np.float32(1.0 / TEXEL_MM) + self._tex_offset
        image = cv2.remap(
            ph.albedo, eye.upsample(tex_map), None, cv2.INTER_LINEAR,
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
        uv, relief, _, ok = self._intersect(eye.rays[sub], eye.centre, T_mid)
        hit = np.column_stack([uv.reshape(-1, 2), relief[..., 0].ravel()]).astype(float)
        ends = [eye.project(hit @ T[:3, :3].T + T[:3, 3]) for T in (T_start, T_end)]
        flow = ends[1] - ends[0]
        px = eye.grid_px[sub].reshape(-1, 2)
        ok = ok.ravel()
        use = ok if ok.sum() >= 3 else np.ones(len(ok), bool)
        return fit_affine_flow(px[use], flow[use]), float(np.max(np.linalg.norm(flow[use], axis=1)))


@lru_cache(maxsize=1)
def _eye_pool() -> ThreadPoolExecutor:
    """Worker threads shared by all worlds for rendering the second eye."""
    return ThreadPoolExecutor(max_workers=2, thread_name_prefix="world-eye")
