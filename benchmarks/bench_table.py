"""Turntable drivers against the emulated drives: rate accuracy, acceleration-limit adherence, stop times.

Run: .venv/bin/python benchmarks/bench_table.py [--quick]
Prints three tables (results go in benchmarks/README_table.md). Everything runs on python-can virtual buses in
this process, except the last table (benchctl table spin in a subprocess over slcan on a pty, stopped by SIGINT).
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
import uuid

import can
import numpy as np

from drivers.base import TableLimits
from drivers.cia402 import Cia402Table
from drivers.odrive_can import ODriveCanTable
from sim.cia402_device import EmulatedCia402Drive
from sim.odrive_device import VEL_RAMP_RATE_ENDPOINT, EmulatedODrive
from sim.slcan_adapter import SlcanAdapter



# the bench's limits for these runs: rates up to 6 rad/s at any gear ratio (the ODrive's default follows its
# firmware's 2 turn/s at the motor)
LIMITS = TableLimits(max_rate_rad_s=6.0)


def make(kind: str, gear_ratio: float = 1.0):
    ch = uuid.uuid4().hex
    bus = can.Bus(interface="virtual", channel=ch)
    if kind == "cia402":
        drive = EmulatedCia402Drive(bus, gear_ratio=gear_ratio).start()
        table = Cia402Table(channel=ch, gear_ratio=gear_ratio, limits=LIMITS)
    else:
        endpoint = VEL_RAMP_RATE_ENDPOINT if kind == "odrive (drive ramps)" else None
        firmware = "0.5.6" if "0.5" in kind else "0.6.11"
        drive = EmulatedODrive(bus, gear_ratio=gear_ratio, vel_ramp_rate_rev_s2=20.0 * gear_ratio,
                               vel_ramp_rate_endpoint=endpoint, firmware=firmware).start()
        table = ODriveCanTable(channel=ch, gear_ratio=gear_ratio, vel_ramp_rate_endpoint=endpoint, limits=LIMITS)
    table.connect()
    table.enable()

    def close():
        table.disable()
        table.close()
        drive.close()
        bus.shutdown()

    return table, drive, close


KINDS = ["odrive (drive ramps)", "odrive (host ramp)", "odrive 0.5 (host ramp)", "cia402"]


def feedback_table(seconds):
    """CiA 402 feedback by TPDO at every SYNC: the SYNC period achieved and the age of state()'s feedback."""
    print(f"\n## CiA 402 PDO feedback ({seconds:g} s at 1 rad/s; SYNC every 0.010 s, TPDO1+2 at every SYNC)")
    print("| SYNC period median / p99 / max, ms | TPDO2 per SYNC | state() feedback age median / max, ms |")
    print("|---|---|---|")
    table, drive, close = make("cia402")
    sniffer = can.Bus(interface="virtual", channel=table.channel)
    table.set_rate(1.0, 10.0)
    time.sleep(0.3)
    while sniffer.recv(0.0) is not None:
        pass
    ages, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        st = table.state()
        ages.append(time.monotonic() - st.t)
        time.sleep(0.003)
    frames = list(iter(lambda: sniffer.recv(0.0), None))
    syncs = np.array([m.timestamp for m in frames if m.arbitration_id == 0x080])
    tpdo2 = sum(1 for m in frames if m.arbitration_id == 0x280 + table.node)
    period = np.diff(syncs) * 1e3
    print(f"| {np.median(period):.2f} / {np.percentile(period, 99):.2f} / {period.max():.2f} | "
          f"{tpdo2 / len(syncs):.3f} | {1e3 * np.median(ages):.2f} / {1e3 * max(ages):.2f} |")
    sniffer.shutdown()
    close()


def rate_table(rates, gear_ratios):
    print("\n## Commanded vs achieved rate (steady state, 0.3 s after the ramp)")
    print("| driver | gear | commanded rad/s | feedback - cmd (rad/s) | shaft truth - cmd (rad/s) |")
    print("|---|---|---|---|---|")
    for kind in KINDS:
        for g in gear_ratios:
            table, drive, close = make(kind, g)
            for rate in rates:
                table.set_rate(rate, 10.0)
                time.sleep(abs(rate) / 10.0 + 0.3)
                st = table.state()
                truth = drive.shaft.state(st.t)[1]
                print(f"| {kind} | {g:g} | {rate:+.3f} | {st.rate_rad_s - rate:+.2e} | {truth - rate:+.2e} |")
            close()


def accel_table(accels):
    print("\n## Acceleration-limit adherence (0 -> 2 rad/s, hold 0.3 s, -> 0; shaft truth sampled every 0.25 ms)")
    print("| driver | limit rad/s^2 | max inst. / limit | max mean over 4 feed periods / limit | "
          "spin-up time / ideal |")
    print("|---|---|---|---|---|")
    for kind in KINDS:
        for a in accels:
            table, drive, close = make(kind)
            clock = drive.clock
            t0 = clock.now()
            table.set_rate(2.0, a)
            while abs(drive.shaft.state(clock.now())[1] - 2.0) > 1e-4:
                time.sleep(0.001)
            t_up = clock.now() - t0
            time.sleep(0.3)  # hold, so that windows see the ramps one at a time
            table.stop(accel_rad_s2=a)
            t1 = clock.now()
            t = np.arange(t0, t1, 2.5e-4)
            _, rate, acc = drive.shaft.state(t)
            w = 4 * table.cycle_period_s
            n = int(round(w / 2.5e-4))
            mean = np.abs(rate[n:] - rate[:-n]) / w
            print(f"| {kind} | {a:g} | {np.max(np.abs(acc)) / a:.3f} | {np.max(mean) / a:.3f} | "
                  f"{t_up / (2.0 / a):.3f} |")
            close()


def stop_table(reps):
    print("\n## Stop times in process (stop() from 2 rad/s at 10 rad/s^2: ideal ramp 0.200 s)")
    print("| driver | at rest (feedback) median / max, s | at rest and idle median / max, s |")
    print("|---|---|---|")
    for kind in KINDS:
        rest, idle = [], []
        for _ in range(reps):
            table, drive, close = make(kind)
            table.set_rate(2.0, 10.0)
            time.sleep(0.4)
            t0 = time.monotonic()
            table.stop()
            rest.append(time.monotonic() - t0)
            table.disable()
            idle.append(time.monotonic() - t0)
            close()
        print(f"| {kind} | {np.median(rest):.3f} / {max(rest):.3f} | {np.median(idle):.3f} / {max(idle):.3f} |")


def sigint_table(reps):
    print("\n## SIGINT to `benchctl table spin` over slcan (subprocess), ODrive, 2 rad/s at 10 rad/s^2 "
          "(ideal ramp 0.200 s)")
    print("| run | signal -> drive idle, s | rate at idle, rad/s | axis error |")
    print("|---|---|---|---|")
    for i in range(reps):
        ch = uuid.uuid4().hex
        bus = can.Bus(interface="virtual", channel=ch)
        drive = EmulatedODrive(bus, watchdog_timeout_s=0.3, encoder_period_s=0.02, vel_ramp_rate_rev_s2=5.0).start()
        adapter = SlcanAdapter(can.Bus(interface="virtual", channel=ch)).start()
        proc = subprocess.Popen([sys.executable, "-m", "benchctl.cli", "table", "spin", "--interface", "slcan",
                                 "--channel", adapter.port, "--bus-opt", "sleep_after_open=0", "--rate", "2",
                                 "--accel", "10", "--seconds", "30"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        while drive.snapshot().rate_rad_s < 2.0 * (1 - 1e-6):
            if proc.poll() is not None:
                raise RuntimeError(f"benchctl table spin exited {proc.returncode}: {proc.stderr.read()}")
            time.sleep(0.002)
        time.sleep(0.3)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        while not (snap := drive.snapshot()).idle:
            time.sleep(0.001)
        print(f"| {i + 1} | {time.monotonic() - t0:.3f} | {snap.rate_rad_s:.4f} | 0x{snap.axis_error:x} |")
        proc.wait(timeout=10)
        adapter.close()
        adapter.bus.shutdown()
        drive.close()
        bus.shutdown()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rates and repetitions")
    args = ap.parse_args()
    rates = [0.5, -2.0] if args.quick else [0.1, 0.5, 2.0, -2.0, 6.0]
    rate_table(rates, [1.0] if args.quick else [1.0, 36.0])
    accel_table([4.0] if args.quick else [1.0, 4.0, 20.0])
    stop_table(2 if args.quick else 5)
    feedback_table(1.0 if args.quick else 5.0)
    sigint_table(2 if args.quick else 5)


if __name__ == "__main__":
    main()
