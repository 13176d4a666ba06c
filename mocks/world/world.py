"""The simulated stereo world: a phantom on the robot flange seen by the fixed stereo laparoscope."""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable

import cv2
import numpy as np

from mocks.world.blur import first_instant, fit_affine_flow, motion_blur, passes_for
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

RELIEF_ITERATIONS = 5
REFERENCE_DISTANCE_MM = 100.0
GAIN_SCALE = 128.0  # shading gain is carried as uint8 / GAIN_SCALE (up to 2x, steps of 0.8 %)
SAMPLE_ROW = 1024  # cv2.remap wants < 32767 rows and columns: point lists are folded into rows
MOTION_SUBSAMPLE = 7  # every 7th coarse ray estimates the motion over the exposure


def _sample(image: np.ndarray, col_row: np.ndarray) -> np.ndarray:
    """Bilinear samples of `image` at (N, 2) texel coordinates (0 outside), via cv2.remap."""
    n = len(col_row)
    rows = -(-n // SAMPLE_ROW)
    pts = np.zeros((rows * SAMPLE_ROW, 2), np.float32)
    pts[:n] = col_row
    out = cv2.remap(
        image, pts.reshape(rows, SAMPLE_ROW, 2), None, cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
    )  # fmt: skip
    return out.reshape(rows * SAMPLE_ROW, *out.shape[2:])[:n]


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
        integrates the motion it describes over the exposure.
        """
        exp = self.config.exposure_s
        t0, t1 = t_s - exp / 2, t_s + exp / 2
        blur = self.config.blur and exp > 0
        if blur:
            T_start, T_end = self.T_cam_phantom(pose_at(t0)), self.T_cam_phantom(pose_at(t1))
            T_mid = self.T_cam_phantom(pose_at(t_s))
        out = []
        for side, eye in enumerate(self.eyes):
            passes, flow_affine = 0, None
            if blur:
                flow_affine, motion_px = self._motion(eye, T_mid, T_start, T_end)
                passes = passes_for(motion_px)
            t_first = t0 + exp * first_instant(passes) if passes else t_s
            image = self._shade(eye, self.T_cam_phantom(pose_at(t_first)))
            if passes:
                image = motion_blur(image, flow_affine, passes)
            out.append(self._sensors[side].apply(image, self._frame_seed(t_s, side)))
        return out[0], out[1]

    def _frame_seed(self, t_s: float, side: int) -> int:
        key = f"{self.config.seed}:{round(t_s * 1e6)}:{side}".encode()
        return int.from_bytes(hashlib.blake2b(key, digest_size=4).digest(), "little")

    def _heights(self, uv: np.ndarray) -> np.ndarray:
        """Relief (mm) at (N, 2) plane points via cv2.remap on the height map (0 off the plate)."""
        return _sample(self.phantom.height_mm, uv / RELIEF_TEXEL_MM + self._relief_offset)

    def _intersect(
        self, rays: np.ndarray, centre: np.ndarray, T_cam_phantom: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Surface points (phantom frame) hit by the rays, the ray origin, and which rays hit it.

        Fixed-point iteration on the height field: move along the ray to the height found at the
        current hit; it converges fast because the relief's slope times the ray's obliquity is small.
        """
        R, t = T_cam_phantom[:3, :3], T_cam_phantom[:3, 3]
        origin = R.T @ (centre - t)
        dirs = rays @ R  # R^T d per ray
        facing = dirs[:, 2] < -1e-9
        dz = np.where(facing, dirs[:, 2], -1e-9)
        s = -origin[2] / dz
        uv = origin[:2] + s[:, None] * dirs[:, :2]
        for _ in range(RELIEF_ITERATIONS):
            s = (self._heights(uv) - origin[2]) / dz
            uv = origin[:2] + s[:, None] * dirs[:, :2]
        hit = np.column_stack([uv, self._heights(uv)])
        return hit, origin, facing & (s > 0)

    def _shade(self, eye: Eye, T_cam_phantom: np.ndarray) -> np.ndarray:
        """Sharp shaded BGR frame of one eye at one pose (before sensor effects)."""
        hit, origin, ok = self._intersect(eye.rays, eye.centre, T_cam_phantom)
        gh, gw = eye.grid_shape
        ph, light = self.phantom, self.config.light
        cr = (hit[:, :2] / RELIEF_TEXEL_MM + self._relief_offset).astype(np.float32)
        slope = _sample(ph.slope, cr).reshape(-1, 2)
        normal = np.column_stack([-slope, np.ones(len(slope))])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        R, t = T_cam_phantom[:3, :3], T_cam_phantom[:3, 3]
        to_light = R.T @ (np.asarray(light.position_cam_mm) - t) - hit
        dist = np.linalg.norm(to_light, axis=1, keepdims=True)
        L = to_light / dist
        V = origin - hit
        V /= np.linalg.norm(V, axis=1, keepdims=True)
        H = L + V
        H /= np.linalg.norm(H, axis=1, keepdims=True)
        diffuse = np.clip(np.sum(normal * L, axis=1), 0, None)
        spec = np.clip(np.sum(normal * H, axis=1), 0, None) ** ph.shininess
        fall = (REFERENCE_DISTANCE_MM / dist[:, 0]) ** 2 if light.falloff else 1.0
        energy = light.intensity * fall * (1.0 - self.config.vignetting * eye.radius**2) * ok
        gain = energy * (light.ambient + (1 - light.ambient) * diffuse)
        highlight = energy * light.specular * ph.specular * spec * 255.0
        tex_map = (hit[:, :2] / TEXEL_MM + self._tex_offset).astype(np.float32)
        full_map = eye.upsample(tex_map.reshape(gh, gw, 2))
        image = cv2.remap(
            ph.albedo, full_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
            borderValue=(*BACKGROUND_BGR, 0),
        )  # fmt: skip
        shade = np.empty((gh, gw, 2), np.uint8)
        shade[..., 0] = np.clip(gain * GAIN_SCALE + 0.5, 0, 255).reshape(gh, gw)
        shade[..., 1] = np.clip(highlight + 0.5, 0, 255).reshape(gh, gw)
        gain_full, spec_full = cv2.split(eye.upsample(shade))
        image = cv2.multiply(
            image, cv2.cvtColor(gain_full, cv2.COLOR_GRAY2BGRA), scale=1.0 / GAIN_SCALE
        )
        image = cv2.add(image, cv2.cvtColor(spec_full, cv2.COLOR_GRAY2BGRA))
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)

    def _motion(
        self, eye: Eye, T_mid: np.ndarray, T_start: np.ndarray, T_end: np.ndarray
    ) -> tuple[np.ndarray, float]:
        """Affine fit of the image motion over the exposure, and its largest length (px).

        The surface seen at mid-exposure on a sparse subset of the coarse rays, projected at the
        exposure's start and end.
        """
        sub = slice(None, None, MOTION_SUBSAMPLE)
        hit, _, ok = self._intersect(eye.rays[sub], eye.centre, T_mid)
        ends = [eye.project(hit @ T[:3, :3].T + T[:3, 3]) for T in (T_start, T_end)]
        flow = ends[1] - ends[0]
        px = eye.grid_px[sub]
        use = ok if ok.sum() >= 3 else np.ones(len(ok), bool)
        return fit_affine_flow(px[use], flow[use]), float(np.max(np.linalg.norm(flow[use], axis=1)))
