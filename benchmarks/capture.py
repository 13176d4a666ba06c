"""Recording throughput for 1080p stereo: can the recorder keep up with 2 x 30 FPS on this CPU?

Frames are pre-rendered by the simulated world (phantom texture plus sensor noise, as the mock
cameras deliver them), then fed to the Recorder (1) as fast as it takes them, and (2) paced at the
target frame rate with a dropping queue, as a live run does. Prints pairs/s, CPU used, drops, size.

    .venv/bin/python benchmarks/capture.py [--seconds 10] [--fps 30] [--scale 1.0] [--codec both]
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from lab.recording import Recorder, RunReader
from mocks.world.config import WorldConfig
from mocks.world.world import StereoWorld
from protocol.records import FrameMeta, StereoFrame


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def render_pairs(n: int, scale: float) -> list[tuple[np.ndarray, np.ndarray]]:
    world = StereoWorld(WorldConfig(blur=False))
    home = world.home_pose
    pairs = []
    for k in range(n):
        pose = home.with_position(home.position + np.array([0.7 * k, -0.4 * k, 0.3 * k]))
        left, right = world.render_static(pose)
        if scale != 1.0:
            left, right = (
                cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
                for im in (left, right)
            )
        pairs.append((left, right))
    return pairs


def run(
    pairs, n_frames: int, fps: float, paced: bool, codec: str, root: Path, queue: int
) -> dict[str, float]:
    run_dir = root / f"{codec}-{'paced' if paced else 'unpaced'}"
    c0, t0 = cpu_s(), time.perf_counter()
    late = 0
    rec = Recorder(run_dir, fps, codec=codec, block_when_full=not paced, max_queue_frames=queue)  # type: ignore[arg-type]
    with rec:
        for k in range(n_frames):
            if paced:
                due = t0 + k / fps
                now = time.perf_counter()
                if now < due:
                    time.sleep(due - now)
                elif now - due > 1.0 / fps:
                    late += 1
            left, right = pairs[k % len(pairs)]
            t = k / fps
            rec.write_frame(StereoFrame(left, right, FrameMeta(k, t, t, k, k)))
    wall = time.perf_counter() - t0
    cpu = cpu_s() - c0
    reader = RunReader(run_dir)
    size = sum(p.stat().st_size for p in run_dir.rglob("seg_*"))
    stored = reader.manifest.counts["frames"]
    return {
        "pairs": n_frames,
        "stored": stored,
        "dropped": reader.manifest.counts["dropped_frames"],
        "late_feeds": late,
        "wall_s": wall,
        "pairs_per_s": n_frames / wall,
        "cpu_cores": cpu / wall,
        "mb_per_pair": size / max(stored, 1) / 1e6,
        "mb_per_s": size / wall / 1e6,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--scale", type=float, default=1.0, help="image scale (1.0 = 1920x1080)")
    ap.add_argument("--distinct", type=int, default=6, help="distinct pre-rendered pairs")
    ap.add_argument("--queue", type=int, default=30, help="frames buffered per eye before dropping")
    ap.add_argument("--tmp", default=None, help="where to write (default: the system temp dir)")
    ap.add_argument("--codec", choices=["HFYU", "raw", "both"], default="both")
    args = ap.parse_args()
    pairs = render_pairs(args.distinct, args.scale)
    h, w = pairs[0][0].shape[:2]
    n = int(args.seconds * args.fps)
    print(f"stereo {w}x{h} BGR, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    codecs = ["HFYU", "raw"] if args.codec == "both" else [args.codec]
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        for codec in codecs:
            for paced in (False, True):
                r = run(pairs, n, args.fps, paced, codec, Path(tmp), args.queue)
                mode = f"{codec} paced {args.fps:g} FPS" if paced else f"{codec} unpaced"
                print(
                    f"{mode:>20}: {r['pairs_per_s']:6.1f} pairs/s, {r['cpu_cores']:.2f} cores, "
                    f"stored {r['stored']}/{r['pairs']}, dropped {r['dropped']}, "
                    f"late feeds {r['late_feeds']}, {r['mb_per_pair']:.2f} MB/pair, "
                    f"{r['mb_per_s']:.0f} MB/s written"
                )
            verdict = "keeps up" if r["dropped"] == 0 else "does NOT keep up"
            print(f"{codec}: {verdict} with stereo {w}x{h} at {args.fps:g} FPS here")


if __name__ == "__main__":
    main()
