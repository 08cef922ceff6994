"""The emulated MTi in a process of its own (so that a benchmark measures the driver's process alone).

    python -m sim.serve_xsens [--baudrate 115200] [--seed 1] [--corrupt-valid-every N]

Starts :class:`sim.xsens_device.XsensSerialEmulator` on a pty on the real clock (a still IMU with white noise),
prints the port's path on the first line of stdout, then serves until stdin closes or SIGTERM. On exit it
prints one line of JSON: frames sent, the device's baud rate history, checksum-valid corrupted counters.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import numpy as np

from drivers.base import WallClock
from sim.xsens_device import XsensSerialEmulator


def still_source(seed: int):
    rng = np.random.default_rng(seed)

    def source(t):
        n = len(t)
        return rng.normal([0.0, 0.0, 9.81], 1e-3, (n, 3)), rng.normal(0.0, 1e-3, (n, 3)), np.full(n, 25.0)

    return source


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baudrate", type=int, default=115200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--corrupt-valid-every", type=int, default=None)
    args = ap.parse_args(argv)
    emu = XsensSerialEmulator(still_source(args.seed), WallClock(), baudrate=args.baudrate,
                              corrupt_valid_every=args.corrupt_valid_every)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    print(emu.start(), flush=True)
    try:
        done.wait()
    finally:
        emu.close()
        print(json.dumps({"frames_sent": emu.frames_sent, "baudrate_history": emu.baudrate_history,
                          "valid_corrupted": len(emu.valid_corrupted_counters)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
