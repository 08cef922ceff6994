"""`benchctl table status|spin|stop`: drive the turntable by hand.

``spin`` runs at ``--rate`` for ``--seconds``, then brings the table to rest (rate feedback near zero) and leaves
it idle before it exits. The rate, acceleration and duration must lie within the driver's limits
(:class:`drivers.base.TableLimits`); anything beyond them is refused before anything moves. Exit codes
(:mod:`benchctl.errors`): 0 done, 2 a setting refused or a signal (the table brought to rest), 3 a drive fault. Ctrl-C (SIGINT) and SIGTERM do the same at once and say so; if the controlled stop fails
the drive is emergency-stopped. If the process is killed outright, the drive's own watchdog (ODrive) or
heartbeat consumer (CiA 402) stops the motor. ``--channel sim`` runs against an emulated drive in this process.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import uuid

from benchctl.cli.common import bus_option, number
from benchctl.errors import EXIT_ABORTED, InputError
from drivers import load_table_driver
from drivers.base import DriverError, LimitExceeded, table_safe_state


class Terminated(Exception):
    """SIGTERM arrived; raised in the main thread so that the safe-state context runs."""




def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["status", "spin", "stop"])
    p.add_argument("--driver", default="odrive-can", choices=["odrive-can", "cia402"])
    p.add_argument("--interface", default="socketcan", help="python-can interface (socketcan, slcan, virtual, ...)")
    p.add_argument("--channel", default="can0", help="python-can channel; 'sim' runs an emulated drive here")
    p.add_argument("--bitrate", type=number("--bitrate", low=1, high=8_000_000, integer=True), default=None,
                   help="CAN bitrate, bit/s")
    p.add_argument("--node", type=number("--node", low=0, high=127, integer=True), default=None,
                   help="drive node id (ODrive default 0, CiA 402 default 1)")
    p.add_argument("--gear-ratio", type=number("--gear-ratio", low=-1000, high=1000), default=1.0,
                   help="motor turns per table turn (1: direct drive)")
    p.add_argument("--rate", type=number("--rate", unit="rad/s"), default=None,
                   help="spin rate, rad/s (positive: right-handed about s1), within the driver's limits")
    p.add_argument("--seconds", type=number("--seconds", low=0, low_open=True, unit="s"), default=None,
                   help="spin duration at rate, s")
    p.add_argument("--accel", type=number("--accel", low=0, low_open=True, unit="rad/s^2"), default=1.0,
                   help="acceleration limit of ramps and stop, rad/s^2")
    p.add_argument("--ramp-endpoint", type=number("--ramp-endpoint", low=0, high=65535, integer=True), default=None,
                   metavar="ID",
                   help="ODrive: endpoint id of axis0.controller.config.vel_ramp_rate in the firmware's "
                        "flat_endpoints.json, so that the drive ramps at --accel itself (default: host-side ramp)")
    p.add_argument("--bus-opt", type=bus_option, action="append", default=[], metavar="KEY=VALUE",
                   help="extra python-can bus argument, e.g. sleep_after_open=0.1 for slcan (repeatable)")


def _start_sim(driver: str, node: int):
    """An emulated drive on a fresh in-process virtual channel; returns (channel, close)."""
    import can

    channel = f"sim-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    if driver == "odrive-can":
        from sim.odrive_device import EmulatedODrive

        dev = EmulatedODrive(bus, node=node, vel_ramp_rate_rev_s2=10.0).start()
    else:
        from sim.cia402_device import EmulatedCia402Drive

        dev = EmulatedCia402Drive(bus, node=node).start()

    def close():
        dev.close()
        bus.shutdown()

    return channel, close


def _print_state(table) -> None:
    st = table.state()
    print(f"t={st.t:.3f} s  angle={math.degrees(st.angle_rad):.2f} deg  rate={st.rate_rad_s:+.4f} rad/s  "
          f"{'closed loop' if st.enabled else 'idle'}  fault={st.fault or 'none'}", flush=True)


def _on_sigterm(signum, frame):
    raise Terminated()


def run(args) -> int:
    if args.action == "spin" and (args.rate is None or args.seconds is None):
        raise InputError("spin: --rate RAD_S and --seconds S are required")
    cls = load_table_driver(args.driver)
    node = args.node if args.node is not None else (0 if args.driver == "odrive-can" else 1)
    interface, channel, close_sim = args.interface, args.channel, None
    extra = {}
    if args.driver == "odrive-can":
        extra["vel_ramp_rate_endpoint"] = args.ramp_endpoint
    if channel == "sim":
        interface = "virtual"
        channel, close_sim = _start_sim(args.driver, node)
        if args.driver == "odrive-can" and args.ramp_endpoint is None:
            from sim.odrive_device import VEL_RAMP_RATE_ENDPOINT

            extra["vel_ramp_rate_endpoint"] = VEL_RAMP_RATE_ENDPOINT
    table = None
    try:
        table = cls(interface=interface, channel=channel, bitrate=args.bitrate, node=node,
                    gear_ratio=args.gear_ratio, bus_kwargs=dict(args.bus_opt), **extra)
        if args.action == "spin":  # refused before anything moves (the driver refuses it again in set_rate)
            table.limits.check_rate(args.rate)
            table.limits.check_accel(args.accel)
            table.limits.check_segment(args.seconds, "--seconds")
    except (LimitExceeded, ValueError) as exc:  # bad input: exit 2 with the line, from benchctl.cli.main
        if table is not None:
            table.close()
        if close_sim:
            close_sim()
        raise InputError(f"{args.action}: {exc}") from exc
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    # Ctrl-C must bring the table to rest even when the parent started us with SIGINT ignored (a background
    # job of a non-interactive shell, nohup): Python keeps an inherited SIG_IGN, so ask for the default handler.
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    estopped: list[str] = []  # filled when the controlled stop failed and the emergency stop was used

    def outcome() -> str:
        if estopped:
            return "controlled stop failed, drive emergency-stopped"
        return "table brought to rest and left idle" if args.action == "spin" else "nothing was commanded to move"

    try:
        table.connect()
        if args.action == "status":
            _print_state(table)
        elif args.action == "stop":
            try:
                table.stop(accel_rad_s2=args.accel)
                table.disable()
            except BaseException as exc:
                estopped.append(str(exc))
                table.emergency_stop()
                raise
            _print_state(table)
        else:
            _spin(table, args, estopped)
        return 0
    except KeyboardInterrupt:
        print(f"interrupted (SIGINT): {outcome()}", file=sys.stderr)
        return EXIT_ABORTED
    except Terminated:
        print(f"terminated (SIGTERM): {outcome()}", file=sys.stderr)
        return EXIT_ABORTED
    finally:
        try:
            table.close()
        finally:
            signal.signal(signal.SIGTERM, previous)
            signal.signal(signal.SIGINT, previous_int)
            if close_sim:
                close_sim()


def _spin(table, args, estopped: list[str]) -> None:
    """Ramp to the rate, hold it for ``args.seconds`` once the feedback is there, then stop (safe state).

    "At rate" means within 1 % of the commanded rate (or 0.01 rad/s, whichever is larger); not reaching it
    within the ramp time plus 2 s is an error (the table is then stopped like after any other failure).
    """
    import time

    def warn(text):
        estopped.append(text)
        print(f"benchctl table spin: {text}", file=sys.stderr, flush=True)

    with table_safe_state(table, log_fn=warn):
        table.enable()
        table.set_rate(args.rate, args.accel)
        print(f"spinning at {args.rate} rad/s (accel {args.accel} rad/s^2) for {args.seconds} s", flush=True)
        tolerance = max(0.01 * abs(args.rate), 0.01)
        allowed_s = abs(args.rate) / args.accel + 2.0
        give_up = time.monotonic() + allowed_s
        while abs((st := table.state()).rate_rad_s - args.rate) > tolerance:
            if time.monotonic() > give_up:
                raise DriverError(f"table did not reach {args.rate} rad/s (+-{tolerance:.3f}) within {allowed_s:.1f} s "
                                  f"(rate {st.rate_rad_s:+.4f} rad/s)")
            time.sleep(0.01)
        end = time.monotonic() + args.seconds
        next_print = time.monotonic()
        while (now := time.monotonic()) < end:
            if now >= next_print:
                _print_state(table)
                next_print = now + 1.0
            else:
                table.state()  # raises TableFault at once when the drive faults
            time.sleep(min(0.05, max(0.0, end - now)))
    _print_state(table)
