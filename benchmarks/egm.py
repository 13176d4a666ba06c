"""EGM on loopback: cycle period (mean/p99/max), loss and extra latency, mock IRC5 vs. the driver's client.

.venv/bin/python benchmarks/egm.py --seconds 10 [--loss 0.05 --jitter-ms 2]

With --follow-s S the driver (AbbRobot) instead streams an S-second xyz trajectory at --speed
mm/s and the feedback rate and the mean deviation of the feedback from the commanded path print:

.venv/bin/python benchmarks/egm.py --follow-s 30 --speed 80
"""

from __future__ import annotations

import argparse
import os
import socket
import time

import numpy as np

from drivers.abb import AbbRobot
from drivers.abb.egm import EgmClient
from mocks.abb import MockIrc5
from protocol.pose import Pose
from protocol.rig import RobotConfig, SafetyLimits
from protocol.trajectory import TrajectorySpec, generate_trajectory

HOME = Pose((400.0, 0.0, 300.0), (0.0, 0.0, 1.0, 0.0))


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def follow(duration_s: float, speed_mm_s: float, seed: int) -> None:
    """Stream an xyz trajectory through the driver; print feedback rate and path deviation."""
    port = _free_port()
    spec = TrajectorySpec(
        stage="xyz", speed_mm_s=speed_mm_s, duration_s=duration_s,
        centre_mm=HOME.position_mm, seed=seed,
    )  # fmt: skip
    traj = generate_trajectory(spec)
    with MockIrc5(egm_remote=("127.0.0.1", port)) as ctl:
        config = RobotConfig(
            host="127.0.0.1", rws_port=ctl.rws_port, egm_port=port, feedback_timeout_s=0.5
        )
        robot = AbbRobot(config, SafetyLimits())
        robot.connect()
        try:
            robot.move_to(HOME, 100.0)
            log = robot.follow(traj)
        finally:
            robot.close()
    t, p = log.positions_mm()
    moving = t >= log.t_start_s
    err = np.linalg.norm(p[moving] - traj.position_at(t[moving] - log.t_start_s), axis=1)
    print(
        f"follow {duration_s:g} s xyz at {speed_mm_s:g} mm/s (seed {seed}): "
        f"feedback {log.feedback_rate_hz():.1f} Hz, {len(log.samples)} samples, lost {log.lost}, "
        f"aborted {log.aborted} {log.abort_reason or ''}"
    )
    print(
        f"feedback vs commanded path: mean {err.mean():.3f} mm, "
        f"p99 {np.percentile(err, 99):.3f} mm, max {err.max():.3f} mm"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--loss", type=float, default=0.0)
    ap.add_argument("--jitter-ms", type=float, default=0.0)
    ap.add_argument("--follow-s", type=float, default=0.0, help="stream a trajectory instead")
    ap.add_argument("--speed", type=float, default=80.0, help="--follow-s speed, mm/s")
    ap.add_argument("--seed", type=int, default=3, help="--follow-s trajectory seed")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    if args.follow_s > 0:
        follow(args.follow_s, args.speed, args.seed)
        return
    port = _free_port()
    client = EgmClient(port, "127.0.0.1")
    with MockIrc5(egm_remote=("127.0.0.1", port)) as ctl:
        ctl.faults.egm_loss, ctl.faults.egm_jitter_s = args.loss, args.jitter_ms / 1000.0
        ctl.set_variable([ctl.task, "st_cmd"], "3")
        ctl.start_execution()
        arrivals, seqs, excess, clock_lat = [], [], [], []
        hold = None
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            fb = client.receive(0.5)
            if fb is None:
                continue
            hold = hold or Pose(fb.pose.position_mm, fb.pose.quat_wxyz)
            client.send_pose(hold)
            arrivals.append(fb.t_host_s)
            seqs.append(fb.seq)
            excess.append(fb.t_host_s - fb.t_robot_s)
            clock_lat.append(fb.clock_latency_s)
        ctl.set_signal(("Local", "DRV_1", "stop_egm"), 1.0)
        sent, dropped = ctl.egm_peer.sent, ctl.egm_peer.dropped
    client.close()
    period_ms = np.diff(arrivals) * 1000.0
    expected = seqs[-1] - seqs[0] + 1
    lost = expected - len(seqs) - client.stale
    print(f"datagrams received {len(seqs)} (stale, read and skipped: {client.stale})")
    print(
        f"cycle period ms: mean {period_ms.mean():.3f}  p99 {np.percentile(period_ms, 99):.3f}  "
        f"max {period_ms.max():.3f}  (nominal 4.000)"
    )
    print(
        f"loss: {lost} of {expected} ({100.0 * lost / expected:.2f} %); mock dropped {dropped} of {sent + dropped}"
    )
    ex = np.asarray(excess) * 1000.0
    print(
        f"latency above the fastest datagram ms: mean {ex.mean():.3f}  p99 {np.percentile(ex, 99):.3f}"
    )
    cl = np.asarray(clock_lat) * 1000.0
    print(
        f"one-way latency by feedBack.time (same host clock) ms: mean {cl.mean():.3f}  p99 {np.percentile(cl, 99):.3f}"
    )


if __name__ == "__main__":
    main()
