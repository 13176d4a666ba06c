"""The simulated stereo world: a phantom on the robot flange seen by the fixed stereo laparoscope."""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable

import cv2
import numpy as np

from mocks.world.blur import first_instant, motion_blur, passes_for
from mocks.world.config import WorldConfig
from mocks.world.eye import Eye
from mocks.world.phantoms import BACKGROUND_BGR, Phantom, build_phantom
from mocks.world.scope import paper_scope_calibration
from mocks.world.sensor import Sensor, mask_image
from mocks.world.truth import WorldTruth, default_truth, home_pose
from protocol.calibration import StereoCalibration
from protocol.pose import Pose

log = logging.getLogger(__name__)

RELIEF_ITERATIONS = 5
REFERENCE_DISTANCE_MM = 100.0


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
        self._sensors = (Sensor(cfg.noise_sigma, keep, size), Sensor(cfg.noise_sigma, keep, size))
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
        """Inner corners of the checkerboard in the plate plane, OpenCV order (row by row, u fastest)."""
        spec = self.config.checkerboard
        j, i = np.meshgrid(np.arange(spec.cols), np.arange(spec.rows))
        u = (j.ravel() - (spec.cols - 1) / 2) * spec.square_mm
        v = (i.ravel() - (spec.rows - 1) / 2) * spec.square_mm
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
        T_start = self.T_cam_phantom(pose_at(t0)) if blur else None
        T_end = self.T_cam_phantom(pose_at(t1)) if blur else None
        out = []
        for side, eye in enumerate(self.eyes):
            passes = 0
            if blur:
                passes = passes_for(
                    self._max_motion_px(eye, T_start, T_end, self.T_cam_phantom(pose_at(t_s)))
                )
            t_first = t0 + exp * first_instant(passes) if passes else t_s
            T = self.T_cam_phantom(pose_at(t_first))
            image, surface_ph = self._shade(eye, T)
            if passes:
                flow = self._flow(eye, surface_ph, T_start, T_end)
                image = motion_blur(image, eye.upsample(flow), eye.identity, passes)
            out.append(self._sensors[side].apply(image, self._frame_seed(t_s, side)))
        return out[0], out[1]

    def _frame_seed(self, t_s: float, side: int) -> int:
        key = f"{self.config.seed}:{round(t_s * 1e6)}:{side}".encode()
        return int.from_bytes(hashlib.blake2b(key, digest_size=4).digest(), "little") & 0x7FFFFFFF

    def _intersect(
        self, eye: Eye, T_cam_phantom: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Surface points (phantom frame) hit by the coarse rays, the ray origin, and the hit mask."""
        R, t = T_cam_phantom[:3, :3], T_cam_phantom[:3, 3]
        origin = R.T @ (eye.centre - t)
        dirs = eye.rays @ R  # R^T d per ray
        dz = dirs[:, 2]
        facing = dz < -1e-9
        dz = np.where(facing, dz, -1e-9)
        s = -origin[2] / dz
        uv = origin[:2] + s[:, None] * dirs[:, :2]
        gh, gw = eye.grid_shape
        ph = self.phantom
        for _ in range(RELIEF_ITERATIONS):
            cr = (uv / 0.25 + self._relief_offset).astype(np.float32).reshape(gh, gw, 2)
            h = cv2.remap(
                ph.height_mm, cr, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            ).reshape(-1)
            s = (h - origin[2]) / dz
            uv = origin[:2] + s[:, None] * dirs[:, :2]
        cr = (uv / 0.25 + self._relief_offset).astype(np.float32).reshape(gh, gw, 2)
        h = cv2.remap(
            ph.height_mm, cr, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        ).reshape(-1)
        hit = np.column_stack([uv, h])
        return hit, origin, facing & (s > 0)

    def _shade(self, eye: Eye, T_cam_phantom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sharp shaded frame for one eye at one pose, and the coarse surface points it shows."""
        hit, origin, ok = self._intersect(eye, T_cam_phantom)
        gh, gw = eye.grid_shape
        ph, light = self.phantom, self.config.light
        cr = (hit[:, :2] / 0.25 + self._relief_offset).astype(np.float32).reshape(gh, gw, 2)
        slope = cv2.remap(
            ph.slope, cr, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
        ).reshape(-1, 2)
        normal = np.column_stack([-slope, np.ones(len(slope))])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        R, t = T_cam_phantom[:3, :3], T_cam_phantom[:3, 3]
        light_ph = R.T @ (np.asarray(light.position_cam_mm) - t)
        to_light = light_ph - hit
        dist = np.linalg.norm(to_light, axis=1, keepdims=True)
        L = to_light / dist
        V = origin - hit
        V /= np.linalg.norm(V, axis=1, keepdims=True)
        H = L + V
        H /= np.linalg.norm(H, axis=1, keepdims=True)
        diffuse = np.clip(np.sum(normal * L, axis=1), 0, None)
        spec = np.clip(np.sum(normal * H, axis=1), 0, None) ** ph.shininess
        fall = (REFERENCE_DISTANCE_MM / dist[:, 0]) ** 2 if light.falloff else 1.0
        vign = 1.0 - self.config.vignetting * eye.radius.reshape(-1) ** 2
        energy = light.intensity * fall * vign * ok
        gain = energy * (light.ambient + (1 - light.ambient) * diffuse)
        highlight = energy * ph.specular * spec * 255.0
        coarse = np.empty((gh, gw, 4), np.float32)
        coarse[..., :2] = (hit[:, :2] / 0.05 + self._tex_offset).reshape(gh, gw, 2)
        coarse[..., 2] = np.clip(gain * 128.0, 0, 255).reshape(gh, gw)
        coarse[..., 3] = np.clip(highlight, 0, 255).reshape(gh, gw)
        full = eye.upsample(coarse)
        tex_map = np.ascontiguousarray(full[..., :2])
        image = cv2.remap(
            ph.albedo,
            tex_map,
            None,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=BACKGROUND_BGR,
        )
        g = cv2.cvtColor(full[..., 2].astype(np.uint8), cv2.COLOR_GRAY2BGR)
        image = cv2.multiply(image, g, scale=1.0 / 128.0)
        spec_img = cv2.cvtColor(full[..., 3].astype(np.uint8), cv2.COLOR_GRAY2BGR)
        image = cv2.add(image, spec_img)
        return image, hit

    def _max_motion_px(
        self, eye: Eye, T_start: np.ndarray, T_end: np.ndarray, T_mid: np.ndarray
    ) -> float:
        """Largest image motion over the exposure of the surface seen at mid-exposure (coarse estimate)."""
        hit, _, _ = self._intersect(eye, T_mid)
        return float(np.max(np.linalg.norm(self._flow(eye, hit, T_start, T_end), axis=2)))

    def _flow(
        self, eye: Eye, surface_ph: np.ndarray, T_start: np.ndarray, T_end: np.ndarray
    ) -> np.ndarray:
        """Coarse-grid image motion (px) of the given surface points from exposure start to end."""
        ends = [eye.project(surface_ph @ T[:3, :3].T + T[:3, 3]) for T in (T_start, T_end)]
        return (ends[1] - ends[0]).astype(np.float32).reshape(*eye.grid_shape, 2)
