"""CoTracker3 speed on CPU: seconds per online window, new frames/s, stereo-pair latency.

Runs four configurations of this implementation's online model on a stream of 384x512 windows
(16 frames, step 8, 9 queries): "ref-sched" (the reference's schedule: all 16 frames re-encoded
in one batch, exact transformer), "exact" (per-frame encoding with the bit-exact feature cache),
"fast" (exact + fused attention and the virtual-track shortcut) and "bf16" (exact under CPU
bfloat16 autocast: faster where the CPU has bf16 instructions, not equal to the reference).
Then the offline model on a stereo pair (T=2). Timing does not depend on the weights, so random ones are used unless --weights-dir.

    python benchmarks/cotracker3.py [--threads 2] [--windows 4] [--weights-dir D]

On a machine shared with other work, wall times swing; with --threads 1 the process-CPU
seconds printed beside them measure the work itself.

With --reference-src pointing at a checkout of the reference implementation
(facebookresearch/co-tracker; the folder that holds its `cotracker` package), the reference
models are built with the same weights and timed in the same process, on the same video, and
their outputs are compared with this implementation's:

    python benchmarks/cotracker3.py --reference-src ~/src/co-tracker
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from tracking.cotracker3.offline import CoTracker3Offline
from tracking.cotracker3.online import CoTracker3Online
from tracking.cotracker3.predictor import OfflinePredictor, grid_points
from tracking.cotracker3.weights import load_weights

H, W = 384, 512
STEP, WINDOW = 8, 16
ITERS = 6


def synthetic_video(frames: int, seed: int = 0) -> torch.Tensor:
    """A smooth random texture translating by (+2, +1) px per frame, RGB 0..255."""
    g = torch.Generator().manual_seed(seed)
    canvas = torch.nn.functional.interpolate(
        torch.rand(1, 3, (H + frames) // 8, (W + 2 * frames) // 8, generator=g),
        size=(H + frames, W + 2 * frames),
        mode="bicubic",
        align_corners=True,
    )[0]
    crops = [canvas[:, t : t + H, 2 * t : 2 * t + W] for t in range(frames)]
    return (torch.stack(crops)[None].clamp(0, 1) * 255).round()


def queries_3x3() -> torch.Tensor:
    xy = grid_points(3, (100, 100)) + torch.tensor([W / 2 - 50, H / 2 - 50])
    return torch.cat([torch.zeros(1, 9, 1), xy], dim=-1)


def run_online(
    model: CoTracker3Online,
    video: torch.Tensor,
    queries: torch.Tensor,
    windows: int,
    bf16: bool = False,
):
    """Wall and process-CPU seconds for each window of a stream, and the final outputs."""
    model.init_video_online_processing()
    times, cpu, out = [], [], None
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        for k in range(windows):
            t0, c0 = time.perf_counter(), time.process_time()
            out = model(video[:, k * STEP : k * STEP + WINDOW], queries, iters=ITERS)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return times, cpu, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--windows", type=int, default=4, help="windows per stream (>= 2)")
    parser.add_argument("--repeats", type=int, default=3, help="stereo-pair repetitions")
    parser.add_argument("--weights-dir", type=Path, default=None)
    parser.add_argument(
        "--reference-src", type=Path, default=None, help="checkout of the reference co-tracker"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"
    )

    torch.manual_seed(0)  # the same random weights in every run (coordinate diffs comparable)
    online = CoTracker3Online().eval()
    offline = CoTracker3Offline().eval()
    if args.weights_dir is not None:
        load_weights(online, args.weights_dir / "scaled_online.pth")
        load_weights(offline, args.weights_dir / "scaled_offline.pth")
    video = synthetic_video(STEP * (args.windows - 1) + WINDOW)
    queries = queries_3x3()

    configs: dict[str, dict[str, Any]] = {
        "ref-sched": dict(cache=False, batch=None, fast=False),
        "exact": dict(cache=True, batch=1, fast=False),
        "fast": dict(cache=True, batch=1, fast=True),
        "bf16": dict(cache=True, batch=1, fast=False, bf16=True),
    }
    results = {}
    for name, cfg in configs.items():
        online.cache_features, online.encoder_batch = cfg["cache"], cfg["batch"]
        online.set_fast(cfg["fast"])
        times, cpu, out = run_online(
            online, video, queries, args.windows, bf16=cfg.get("bf16", False)
        )
        steady, best = statistics.median(times[1:]), min(times[1:])
        results[name] = out
        print(
            f"online {name:9s}: first window {times[0]:.2f} s; later windows median "
            f"{steady:.2f} s ({STEP / steady:.2f} new frames/s), best {best:.2f} s "
            f"({STEP / best:.2f} new frames/s); all {[round(t, 2) for t in times]}; "
            f"process CPU s/window {statistics.median(cpu[1:]):.2f}"
        )
    ref_diff = (results["exact"][0] - results["ref-sched"][0]).abs().max().item()
    diff = (results["fast"][0] - results["exact"][0]).abs().max().item()
    bf16_diff = (results["bf16"][0].float() - results["exact"][0]).abs().max().item()
    print(
        f"coords max diff: exact vs reference {ref_diff:.2e} px, fast vs exact {diff:.2e} px, "
        f"bf16 vs exact {bf16_diff:.2e} px (random weights; not a parity mode)"
    )

    pair = video[:, [0, 2]]
    if args.reference_src is not None:
        compare_with_reference(args, online, offline, video, queries, pair, results["exact"])
    for name, fast, bf16 in (("exact", False, False), ("fast", True, False), ("bf16", False, True)):
        offline.set_fast(fast)
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            model_t, pred_t = [], []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                offline(pair, queries, iters=ITERS)
                model_t.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                OfflinePredictor(offline)(pair, queries)  # + 6x6 support grid, as the backend
                pred_t.append(time.perf_counter() - t0)
        print(
            f"stereo pair {name}: model 9 queries "
            f"{statistics.median(model_t):.2f} s, predictor 9+36 tracks "
            f"{statistics.median(pred_t):.2f} s"
        )


def compare_with_reference(args, online, offline, video, queries, pair, exact_out) -> None:
    """Time the reference models (same weights, same inputs) and compare their outputs."""
    sys.path.insert(0, str(args.reference_src.expanduser().resolve()))
    from cotracker.models.build_cotracker import build_cotracker  # type: ignore[import-not-found]

    ref_online = build_cotracker(None, offline=False, window_len=WINDOW).eval()
    ref_online.load_state_dict(online.state_dict(), strict=True)
    ref_offline = build_cotracker(None, offline=True, window_len=60).eval()
    ref_offline.load_state_dict(offline.state_dict(), strict=True)

    ref_online.init_video_online_processing()
    times, cpu = [], []
    with torch.no_grad():
        for k in range(args.windows):
            t0, c0 = time.perf_counter(), time.process_time()
            coords, *_ = ref_online(
                video[:, k * STEP : k * STEP + WINDOW], queries, iters=ITERS, is_online=True
            )
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    steady = statistics.median(times[1:])
    # the reference returns the whole history, this implementation the last window
    diff = (coords[:, -exact_out[0].shape[1] :] - exact_out[0]).abs().max().item()
    print(
        f"online REFERENCE: first window {times[0]:.2f} s; later windows median {steady:.2f} s "
        f"({STEP / steady:.2f} new frames/s); all {[round(t, 2) for t in times]}; process CPU "
        f"s/window {statistics.median(cpu[1:]):.2f}; coords max diff vs exact {diff:.2e} px"
    )
    ref_t = []
    with torch.no_grad():
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            ref_coords, *_ = ref_offline(pair, queries, iters=ITERS)
            ref_t.append(time.perf_counter() - t0)
        offline.set_fast(False)
        own = offline(pair, queries, iters=ITERS)[0]
    print(
        f"stereo pair REFERENCE: model 9 queries {statistics.median(ref_t):.2f} s; coords max "
        f"diff vs exact {(ref_coords - own).abs().max().item():.2e} px"
    )


if __name__ == "__main__":
    main()
