"""Run a mock UR controller until Ctrl-C: `python -m mocks.ur --host 127.0.0.2`."""

from __future__ import annotations

import argparse
import logging
import signal
import time

from mocks.ur.controller import MockURController

log = logging.getLogger("mocks.ur")


def _interrupt(*_: object) -> None:
    raise KeyboardInterrupt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--host", default="127.0.0.2", help="loopback address to bind (127.x.y.z)")
    ap.add_argument("--cycle-hz", type=float, default=500.0)
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    signal.signal(signal.SIGTERM, _interrupt)  # clean shutdown (frees the shared memory)
    with MockURController(args.host, cycle_hz=args.cycle_hz):
        log.info("mock UR controller on %s (RTDE 30004, dashboard 29999, script 30003)", args.host)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            log.info("stopping")


if __name__ == "__main__":
    main()
