"""EGM on loopback: cycle period (mean/p99/max), loss and extra latency, mock IRC5 vs. the driver's client.

.venv/bin/python benchmarks/egm.py --seconds 10 [--loss 0.05 --jitter-ms 2]
"""

from __future__ import annotations

import argparse
import socket
import time

import numpy as np

from drivers.abb.egm import EgmClient
from mocks.abb import MockIrc5
from protocol.pose import Pose


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--loss", type=float, default=0.0)
    ap.add_argument("--jitter-ms", type=float, default=0.0)
    args = ap.parse_args()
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
