"""`benchctl imu info|record`: talk to an IMU by hand.

    benchctl imu info   --driver xsens-serial --port PORT [--baudrate B]
    benchctl imu record --driver xsens-serial --port PORT [--baudrate B] [--fixed-baudrate] --rate HZ --samples N --out FILE.csv
    benchctl imu record --driver xsens-can --interface I --channel C [--bitrate B] --rate HZ --samples N --out F
    benchctl imu record --driver NAME --port PORT [--opt KEY=VALUE ...] --rate HZ --samples N --out F
    benchctl imu record --station FILE --rate HZ --samples N --out F

``record`` writes the recording's ``imu.csv`` columns (t s, ax ay az m/s^2, gx gy gz rad/s) plus ``temp`` (deg C),
``counter`` and ``status``, flushed as it goes, and prints what it saw on the wire. Over Xbus the port's baud
rate is found when ``--baudrate`` is not given, and switched when ``--rate`` needs more (``--fixed-baudrate``:
refuse instead). ``--port sim`` /
``--channel sim`` starts an emulated MTi in this process (fed by sim.physics, table at rest); ``--sim-speed``
runs it on a virtual clock that many times faster than real time.
Exit codes (:mod:`benchctl.errors`): 0 done, 2 a setting refused or Ctrl-C, 3 a device or port error (the
message says which port and what was expected).
"""

from __future__ import annotations

import argparse
import contextlib
import uuid

from benchctl.cli.common import bus_option, driver_option, number
from benchctl.errors import EXIT_ABORTED, EXIT_PASS, InputError
from drivers import load_imu_driver
from drivers.base import DriverError

CSV_COLUMNS = ("t", "ax", "ay", "az", "gx", "gy", "gz", "temp", "counter", "status")
FLUSH_EVERY = 200  # samples between flushes of the CSV file


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["info", "record"])
    p.add_argument("--driver", default=None,
                   help="IMU driver name: xsens-serial (default), xsens-can, line-serial or an installed plugin's")
    p.add_argument("--station", help="take the driver and its options from this station file's imu section")
    p.add_argument("--opt", type=driver_option, action="append", default=[], metavar="KEY=VALUE",
                   help="a driver option (its constructor argument; the value in YAML), repeatable")
    serial = p.add_argument_group("xsens-serial")
    serial.add_argument("--port", help="serial port or pyserial URL (socket://host:port); 'sim' runs an emulated MTi")
    serial.add_argument("--baudrate", type=number("--baudrate", low=1, high=16_000_000, integer=True), default=None,
                        help="the IMU's current baud rate (default: found by trying the Xbus rates)")
    serial.add_argument("--fixed-baudrate", action="store_true",
                        help="never switch the IMU's baud rate (default: switched to the lowest that carries --rate)")
    serial.add_argument("--precision", default="f32", choices=["f32", "fp1220", "fp1632", "f64"],
                        help="number format asked for accelerations and rates (default f32)")
    can_group = p.add_argument_group("xsens-can")
    can_group.add_argument("--interface", default="socketcan", help="python-can interface (socketcan, slcan, ...)")
    can_group.add_argument("--channel", help="python-can channel (can0, /dev/ttyACM0, ...); 'sim' runs an emulated MTi")
    can_group.add_argument("--bitrate", type=number("--bitrate", low=1, high=8_000_000, integer=True), default=None,
                           help="CAN bitrate, bit/s")
    can_group.add_argument("--serial", default="", help="DUT serial to report (CAN frames carry no identity)")
    can_group.add_argument("--bus-opt", type=bus_option, action="append", default=[], metavar="KEY=VALUE",
                           help="extra python-can bus argument, e.g. sleep_after_open=0.1 for slcan (repeatable)")
    rec = p.add_argument_group("record")
    rec.add_argument("--rate", type=number("--rate", low=0, low_open=True, high=2000, unit="Hz"), default=100.0,
                     help="output rate, Hz (default 100)")
    rec.add_argument("--samples", type=number("--samples", low=1, high=10**9, integer=True),
                     help="number of samples to record")
    rec.add_argument("--out", help="CSV file to write")
    p.add_argument("--timeout", type=number("--timeout", low=0, low_open=True, high=3600, unit="s"), default=2.0,
                   help="bound of every wait for the device, s (also of wall time with a fast --sim-speed)")
    p.add_argument("--sim-speed", type=number("--sim-speed", low=0.1, high=1000), default=1.0,
                   help="with 'sim': virtual clock speed (1 = real time)")
    p.add_argument("--sim-seed", type=number("--sim-seed", low=0, high=2**32 - 1, integer=True), default=1,
                   help="with 'sim': seed of the simulated sensor errors")


@contextlib.contextmanager
def _open_driver(args):
    """Yield (driver, description); starts and stops the emulator for 'sim'."""
    from benchctl.clock import RealClock, VirtualClock

    clock = RealClock() if args.sim_speed == 1.0 else VirtualClock(speed=args.sim_speed)
    options = dict(args.opt)
    if args.station:
        from benchctl.station import load_station

        station = load_station(args.station)
        if station.imu is None:
            raise InputError(f"{args.station}: a simulated station has no IMU driver to talk to")
        args.driver = args.driver or station.imu.name
        options = {**station.imu.options, **options}
    args.driver = args.driver or "xsens-serial"
    cls = load_imu_driver(args.driver)
    with contextlib.ExitStack() as stack:
        if args.driver == "xsens-serial":
            port = args.port or options.pop("port", None)
            if not port:
                raise InputError("--port is required for --driver xsens-serial (or --port sim)")
            if port == "sim":
                emu = _sim_serial(args, clock)
                stack.callback(emu.close)
                port = emu.start()
            options = {"baudrate": args.baudrate, "precision": args.precision, "min_wall_timeout_s": args.timeout,
                       "switch_baudrate": not args.fixed_baudrate, **options}
            imu = cls(port=port, clock=clock, timeout_s=args.timeout, **options)
            where = f"{args.port or port}" + (f" ({port})" if args.port == "sim" else "")
        elif args.driver == "xsens-can":
            if not args.channel:
                raise InputError("--channel is required for --driver xsens-can (or --channel sim)")
            interface, channel = args.interface, args.channel
            if channel == "sim":
                interface, channel = "virtual", f"benchctl-imu-sim-{uuid.uuid4().hex}"
                stack.enter_context(_sim_can(args, clock, channel))
            imu = cls(interface=interface, channel=channel, bitrate=args.bitrate, clock=clock,
                      timeout_s=args.timeout, serial=args.serial or ("SIM-0001" if args.channel == "sim" else ""),
                      bus_kwargs=dict(args.bus_opt), min_wall_timeout_s=args.timeout, **options)
            where = f"CAN {interface}:{channel}"
        else:
            imu, where = _other_driver(args, cls, options, clock, stack)
        stack.callback(imu.close)
        imu.open()
        yield imu, where


def _other_driver(args, cls, options: dict, clock, stack):
    """Any other driver: ``--port`` (``sim``: the class's emulator), ``--baudrate``, the clock and timeouts where
    its constructor takes them, and its own options."""
    import inspect

    params = inspect.signature(cls.__init__).parameters
    port = args.port or options.pop("port", None)
    if port == "sim":
        if not hasattr(cls, "emulator"):
            raise InputError(f"driver {args.driver} has no emulator for --port sim")
        emu = cls.emulator(_sim_world(args).imu_raw, clock, **{k: v for k, v in options.items() if k in params})
        stack.callback(emu.close)
        port = emu.start()
    given = {"port": port, "baudrate": args.baudrate, "clock": clock, "timeout_s": args.timeout,
             "min_wall_timeout_s": args.timeout, "serial": args.serial or None}
    kwargs = {k: v for k, v in given.items() if v is not None and k in params}
    try:
        imu = cls(**{**kwargs, **options})
    except TypeError as exc:
        raise InputError(f"driver {args.driver}: {exc}") from None
    return imu, f"{args.driver} on {args.port or port}" + (f" ({port})" if args.port == "sim" else "")


def _sim_world(args):
    from sim.physics import World

    return World.default(seed=args.sim_seed)


def _sim_serial(args, clock):
    from sim.xsens_device import XsensSerialEmulator

    return XsensSerialEmulator(_sim_world(args).imu_raw, clock, baudrate=args.baudrate or 115200,
                               device_id=0x03700000 + args.sim_seed % 0x10000)  # as shipped: 115200


@contextlib.contextmanager
def _sim_can(args, clock, channel):
    import can

    from sim.xsens_device import XsensCanEmulator

    bus = can.Bus(interface="virtual", channel=channel)
    emu = XsensCanEmulator(_sim_world(args).imu_raw, clock, bus, rate_hz=int(args.rate))
    try:
        emu.start()
        yield emu
    finally:
        emu.close()
        bus.shutdown()


def _fmt(x) -> str:
    if x is None:
        return "nan"
    return repr(float(x)) if isinstance(x, float) else str(x)


def _row(s) -> str:
    return ",".join((repr(s.t), *map(repr, s.accel), *map(repr, s.gyro), _fmt(s.temperature), _fmt(s.counter),
                     _fmt(s.status))) + "\n"


def _info(imu, where: str) -> None:
    info = imu.device_info()
    baudrate = getattr(imu, "baudrate", None)
    print(f"device: {where}" + (f" at {baudrate} baud" if baudrate else ""))
    print(f"  serial:   {info.serial or '(not reported)'}")
    print(f"  model:    {info.model}")
    if info.firmware:
        print(f"  firmware: {info.firmware}")


def _can_stream_info(imu, timeout_s: float) -> None:
    """Over CAN the identity is not on the wire, but the stream is: its rate and status."""
    imu.start()
    try:
        first, second = imu.read(timeout_s), imu.read(timeout_s)
    except DriverError as exc:
        print(f"  stream:   none ({exc})")
        return
    finally:
        imu.stop()
    steps = max(1, ((second.counter or 0) - (first.counter or 0)) & 0xFFFF)
    print(f"  stream:   {steps / (second.t - first.t):.2f} Hz, status 0x{second.status or 0:08X}")


def _record(args, imu, where: str) -> int:
    if args.samples is None or not args.out:
        raise InputError("record: --samples N and --out FILE.csv are required")
    _info(imu, where)
    before = getattr(imu, "baudrate", None)
    imu.configure(args.rate)
    if before and imu.baudrate != before:
        print(f"  baud rate: switched from {before} to {imu.baudrate} for {args.rate:g} Hz")
    n = 0
    first = last = None
    interrupted = False
    with open(args.out, "w", encoding="utf-8") as out:
        out.write(",".join(CSV_COLUMNS) + "\n")
        imu.start()
        try:
            while n < args.samples:
                s = imu.read(args.timeout)
                out.write(_row(s))
                n += 1
                first = first or s
                last = s
                if n % FLUSH_EVERY == 0:
                    out.flush()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            out.flush()
            with contextlib.suppress(DriverError):
                imu.stop()
    st = imu.stats
    span = (last.t - first.t) if first and last else 0.0
    print(f"recorded {n} samples to {args.out}" + (" (interrupted)" if interrupted else ""))
    if n > 1:
        print(f"  time:     {first.t:.4f} .. {last.t:.4f} s ({span:.3f} s, {(n - 1) / span:.2f} Hz)")
    print(f"  gaps:     {st.gaps} ({st.lost_samples} samples lost by the packet counter)")
    print(f"  checksum errors: {st.checksum_errors}, discarded bytes: {st.discarded_bytes}")
    print(f"  clipped samples: {st.clipped_samples}")
    return EXIT_ABORTED if interrupted else EXIT_PASS


def run(args) -> int:
    """Errors (a driver's: exit 3, a setting refused: 2) end in :func:`benchctl.cli.main`."""
    try:
        with _open_driver(args) as (imu, where):
            if args.action == "info":
                _info(imu, where)
                if args.driver == "xsens-can":
                    _can_stream_info(imu, args.timeout)
                return EXIT_PASS
            return _record(args, imu, where)
    except OSError as exc:  # the port itself (missing, gone): the bench's fault like any driver error
        raise DriverError(f"{getattr(exc, 'filename', None) or args.port or args.channel}: "
                          f"{exc.strerror or exc}") from exc
