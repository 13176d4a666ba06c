"""Milliseconds per simulated 1920x1080 stereo pair, per phantom, with motion blur off and on.

Run: .venv/bin/python benchmarks/render.py [--pairs N] [--speed-mm-s V]
The mock cameras need <= 33.3 ms per pair for 30 FPS. Wall time depends on what else the cores
are doing, so the CPU time per pair (all threads) and the load average are printed beside it.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from mocks.world import StereoWorld, WorldConfig
from protocol.pose import Pose


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--speed-mm-s", type=float, default=50.0)
    args = parser.parse_args()
    direction = np.array([0.6, 0.64, -0.48])  # robot-frame unit vector: in-plane and depth motion
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(
        f"{'phantom':<13}{'blur':<6}{'ms/pair median':>16}{'p90':>8}{'FPS':>7}{'CPU ms/pair':>13}"
    )
    for phantom in ("tissue", "print3d", "checkerboard"):
        for blur in (False, True):
            world = StereoWorld(WorldConfig(phantom=phantom, seed=0, blur=blur))
            home = world.home_pose.position

            def pose_at(t: float, world: StereoWorld = world, home: np.ndarray = home) -> Pose:
                phase = np.sin(2 * np.pi * t / 2.0) * 2.0 / (2 * np.pi)  # +-0.32 s of travel
                return world.home_pose.with_position(home + direction * args.speed_mm_s * phase)

            world.render(pose_at, 0.0)  # warm-up
            times = []
            cpu0 = time.process_time()
            for i in range(args.pairs):
                t0 = time.perf_counter()
                world.render(pose_at, 0.1 + i / 30.0)
                times.append(time.perf_counter() - t0)
            cpu_ms = (time.process_time() - cpu0) * 1000 / args.pairs
            ms = np.array(times) * 1000
            med = float(np.median(ms))
            print(
                f"{phantom:<13}{'on' if blur else 'off':<6}{med:>16.1f}"
                f"{np.percentile(ms, 90):>8.1f}{1000 / med:>7.1f}{cpu_ms:>13.1f}"
            )
    print(f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
