"""A line-based serial IMU: one sample per text line (ASCII / CSV), the way most MEMS evaluation boards stream.

    $IMU,1234,5678123,12.5,-3.0,1002.1,0.061,-0.122,0.000,25.1*4F\\r\\n

What a board sends is configured, not coded: ``columns`` names each field of a line in order (``t``,
``counter``, ``ax ay az``, ``gx gy gz``, ``temp``, ``status``; ``-`` for a field to ignore); ``delimiter``
(``,``; None: whitespace); ``prefix`` (required at the start of a line and removed, e.g. ``$IMU,``);
``checksum`` (``none``, or ``nmea``: ``*XX``, the XOR of the bytes between a leading ``$`` and the ``*``);
``accel_scale``, ``gyro_scale``, ``temp_scale`` turn the numbers into m/s^2, rad/s and deg C (mg: 9.80665e-3;
deg/s: pi/180); ``time_scale`` the ``t`` column into s (ms: 1e-3), ``time_wrap`` where it wraps (in its own
units, e.g. 2^32 for a u32 microsecond counter; None: never), ``counter_modulus`` where the counter wraps. A
line that does not parse (a banner, a header line, garbage, a bad checksum, a line cut by the start of
reading) is counted and skipped, never an error.

Rates and commands: ``rates`` the output rates the board offers (Hz; configure refuses others, naming them),
``rate_command`` what sets one (a format string, e.g. ``"ODR {rate:g}\\n"``; None: the board streams at its one
rate, ``rates[0]``), ``start_command`` and ``stop_command`` (None: it always streams), ``ack`` a line the board
answers a command with (None: no answer expected).

Time: the ``t`` column (a board's timestamp) is checked against the ``counter`` and the configured rate by
:mod:`drivers.timebase`, with ``time_tolerance_s`` plus ``rate_tolerance`` of the period (a MEMS sensor's output
rate is often some percent off its nominal value, and the board clock is another clock): what disagrees is
repaired from the counter, or dropped, counted and reported. Without a ``t`` column the time is the counter over
the rate; without a counter, the times are checked against the rate alone. At least one of the two is needed.

Registered through the ``benchctl.imu_drivers`` entry point (``line-serial``), as a third party's driver would
be; :meth:`LineSerialImu.emulator` gives the matching emulator (``sim.line_serial_device``), so that ``--port
sim`` works for a subclass that only fixes a board's settings.
"""

from __future__ import annotations

import collections
import math

import serial

from drivers.base import (Deadline, DeviceInfo, Disconnected, DriverError, DriverTimeout, ImuDriver, ImuSample,
                          SampleBatch, StreamStats, WallClock)
from drivers.serial_port import SerialPortDriver
from drivers.timebase import TimeBase

COLUMN_NAMES = ("t", "counter", "ax", "ay", "az", "gx", "gy", "gz", "temp", "status", "-")
CHECKSUMS = ("none", "nmea")
TIME_TICK_HZ = 1_000_000  # device times are checked in microseconds
MAX_LINE_BYTES = 1024  # longer without a newline: garbage, dropped


def nmea_checksum(body: bytes) -> int:
    """XOR of ``body`` (the bytes between ``$`` and ``*``)."""
    x = 0
    for b in body:
        x ^= b
    return x


class LineSerialImu(SerialPortDriver, ImuDriver):
    """A line-based serial IMU on ``port`` (a device path, a pty, ``socket://``...) at ``baudrate`` (8N1). The
    board's settings are the keyword arguments (module docstring); ``serial`` and ``model`` are reported as the
    device's identity (a text stream carries none); ``timeout_s``: bound of every wait, s on ``clock``."""

    def __init__(self, port: str, baudrate: int = 115200, clock=None, timeout_s: float = 1.0, *,
                 columns: list | tuple = ("t", "ax", "ay", "az", "gx", "gy", "gz"), delimiter: str | None = ",",
                 prefix: str = "", checksum: str = "none", accel_scale: float = 1.0, gyro_scale: float = 1.0,
                 temp_scale: float = 1.0, time_scale: float = 1.0, time_wrap: float | None = None,
                 counter_modulus: int = 1 << 32, rates: list | tuple = (100,), rate_command: str | None = None,
                 start_command: str | None = None, stop_command: str | None = None, ack: str | None = None,
                 time_tolerance_s: float = 2e-3, rate_tolerance: float = 0.1, serial: str = "",
                 model: str = "line-serial IMU", min_wall_timeout_s: float = 0.25):
        columns = [str(c) for c in columns]
        unknown = [c for c in columns if c not in COLUMN_NAMES]
        if unknown:
            raise ValueError(f"columns: unknown {unknown}; expected names from {', '.join(COLUMN_NAMES)}")
        for needed in ("ax", "ay", "az", "gx", "gy", "gz"):
            if needed not in columns:
                raise ValueError(f"columns: {needed!r} missing; a sample needs ax, ay, az, gx, gy, gz")
        if "t" not in columns and "counter" not in columns:
            raise ValueError("columns: need 't' (the board's time stamp) or 'counter' (or both)")
        dupes = {c for c in columns if c != "-" and columns.count(c) > 1}
        if dupes:
            raise ValueError(f"columns: {sorted(dupes)} given more than once")
        if checksum not in CHECKSUMS:
            raise ValueError(f"checksum must be one of {', '.join(CHECKSUMS)}, got {checksum!r}")
        rates = [float(r) for r in rates]
        if not rates or any(not (r > 0 and math.isfinite(r)) for r in rates):
            raise ValueError(f"rates: expected output rates in Hz (> 0), got {rates}")
        for name, value in (("accel_scale", accel_scale), ("gyro_scale", gyro_scale), ("temp_scale", temp_scale),
                            ("time_scale", time_scale)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value != 0):
                raise ValueError(f"{name}: expected a non-zero number, got {value!r}")
        self.port, self.baudrate = port, int(baudrate)
        self.clock = clock or WallClock()
        self.timeout_s, self.min_wall_timeout_s = float(timeout_s), float(min_wall_timeout_s)
        self.columns = columns
        self._index = {c: i for i, c in enumerate(columns) if c != "-"}
        self.delimiter = delimiter
        self.prefix = prefix.encode("ascii")
        self.checksum = checksum
        self.accel_scale, self.gyro_scale, self.temp_scale = float(accel_scale), float(gyro_scale), float(temp_scale)
        self.time_scale = float(time_scale)
        self.time_wrap = time_wrap
        self.counter_modulus = int(counter_modulus)
        self.rates = rates
        self.rate_command, self.start_command, self.stop_command = rate_command, start_command, stop_command
        self.ack = ack
        self.serial, self.model = serial, model
        self.rate_hz: float | None = None
        self.stats = StreamStats()
        self.bad_lines = 0  # lines that did not parse (banner, header, garbage, bad checksum)
        has_time = "t" in self._index
        modulus = round(time_wrap * self.time_scale * TIME_TICK_HZ) if has_time and time_wrap else None
        self._timebase = TimeBase(TIME_TICK_HZ, time_modulus=modulus,
                                  counter_modulus=self.counter_modulus if "counter" in self._index else None,
                                  tolerance_ticks=float(time_tolerance_s) * TIME_TICK_HZ,
                                  rel_tolerance=float(rate_tolerance), where=port, on_event=self._event)
        self._ser = None
        self._reset_stream()

    BOARD: dict = {}  # a subclass for one board puts its settings here (and passes them to this __init__)

    @classmethod
    def emulator(cls, source, clock, **options):
        """The emulated board for these settings (``sim.line_serial_device.LineSerialEmulator``): this class's
        defaults, then ``BOARD`` (a subclass that fixes a board's settings gets a matching emulator for free),
        then ``options`` (board settings, and the emulator's own such as ``rate_hz``; the driver's other options,
        such as ``serial``, are not the board's and are left out)."""
        import inspect

        from sim.line_serial_device import LineSerialEmulator

        board = {p.name: p.default for p in inspect.signature(LineSerialImu.__init__).parameters.values()
                 if p.kind == p.KEYWORD_ONLY and p.name in LineSerialEmulator.BOARD_OPTIONS}
        board.update(cls.BOARD)
        accepted = inspect.signature(LineSerialEmulator.__init__).parameters
        board.update({k: v for k, v in options.items() if k in accepted})
        return LineSerialEmulator(source, clock, **board)

    # ------------------------------------------------------------------ port
    def open(self) -> None:
        if self._ser is not None:
            return
        try:
            self._ser = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=0.02, write_timeout=1.0,
                                              exclusive=True)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise Disconnected(f"{self.port}: cannot open the port ({exc}); is the IMU plugged in and is this the "
                               f"right port?") from None
        self._buf = bytearray()
        self._bytes_in = 0
        self._timebase.reset()
        try:
            self._ser.reset_input_buffer()
            if self.stop_command:
                self._command(self.stop_command)
        except BaseException:
            self.close()
            raise

    def _write(self, text: str) -> None:
        try:
            self._require_open().write(text.encode("ascii"))
        except (serial.SerialException, OSError) as exc:
            raise Disconnected(f"{self.port}: write failed ({exc})") from None

    def _command(self, text: str) -> None:
        """Send a command; with ``ack``, wait for that line (other lines meanwhile are the stream's)."""
        self._write(text)
        if not self.ack:
            return
        deadline = Deadline(self.clock, self.timeout_s, self.min_wall_timeout_s)
        while not deadline.expired():
            for line in self._lines():
                if line.strip() == self.ack.encode("ascii"):
                    return
                self._take_line(line)
        raise DriverTimeout(f"{self.port}: no {self.ack!r} after {text.strip()!r} within {self.timeout_s} s "
                            f"({self._bytes_in} bytes received): wrong port, baud rate or board settings?")

    # ------------------------------------------------------------------ ImuDriver
    def device_info(self) -> DeviceInfo:
        return DeviceInfo(serial=self.serial, model=self.model, extra={"port": self.port, "baudrate": self.baudrate})

    def configure(self, rate_hz: float) -> None:
        rate = float(rate_hz)
        if not any(abs(rate - r) <= 1e-9 * r for r in self.rates):
            raise ValueError(f"{self.port}: the board streams at {', '.join(f'{r:g}' for r in self.rates)} Hz, "
                             f"not {rate_hz:g}")
        if self.rate_command:
            self._command(self.rate_command.format(rate=rate))
        elif len(self.rates) > 1:
            raise ValueError(f"{self.port}: several rates but no rate_command to choose one")
        self.rate_hz = rate

    def start(self) -> None:
        self._require_open()
        self._reset_stream()
        self._timebase.set_rate(self.rate_hz or self.rates[0])
        if self.start_command:
            self._command(self.start_command)

    def stop(self) -> None:
        if self._ser is not None and self.stop_command:
            self._write(self.stop_command)
        self._release(self._timebase.flush() if self._timebase.period_ticks else [])

    def read(self, timeout_s: float | None = None) -> ImuSample:
        if not self._queue:
            self._wait(timeout_s)
        sample = self._queue.popleft()
        self.stats.samples += 1
        return sample

    def read_batch(self, timeout_s: float | None = None) -> SampleBatch:
        if not self._queue:
            self._wait(timeout_s)
        samples = list(self._queue)
        self._queue.clear()
        self.stats.samples += len(samples)
        return SampleBatch.of(samples)

    # ------------------------------------------------------------------ stream
    def _reset_stream(self) -> None:
        self._queue: collections.deque[ImuSample] = collections.deque()
        self._timebase.restart()
        self._counter_base: tuple | None = None  # (last counter, unwrapped) without a t column
        self.stats = StreamStats()

    def _wait(self, timeout_s: float | None) -> None:
        self._require_open()
        deadline = Deadline(self.clock, self.timeout_s if timeout_s is None else timeout_s, self.min_wall_timeout_s)
        while not self._queue:
            if self._timebase.error is not None:
                raise self._timebase.error
            lines = self._lines()
            for line in lines:
                self._take_line(line)
            self.stats.take_time_base(self._timebase.counts)
            if not lines and deadline.expired():
                raise DriverTimeout(f"{self.port}: no IMU sample within {deadline.timeout_s} s ({self._bytes_in} "
                                    f"bytes, {self.bad_lines} lines that did not parse): board silent, not started, "
                                    f"or wrong baud rate, columns or prefix?")

    def _lines(self) -> list[bytes]:
        ser = self._ser
        try:
            chunk = ser.read(ser.in_waiting or 1)
        except (serial.SerialException, OSError) as exc:
            raise Disconnected(f"{self.port}: read failed ({exc}); the IMU or its adapter went away") from None
        if not chunk:
            return []
        self._bytes_in += len(chunk)
        buf = self._buf
        buf += chunk
        *lines, rest = bytes(buf).split(b"\n")
        buf[:] = rest
        if len(buf) > MAX_LINE_BYTES:  # no newline for that long: garbage
            self.stats.discarded_bytes += len(buf)
            buf.clear()
        return lines

    def _take_line(self, line: bytes) -> None:
        values = self._parse(line.rstrip(b"\r"))
        if values is None:
            self.bad_lines += 1
            self.stats.discarded_bytes += len(line) + 1
            return
        if self._timebase.period_ticks is None:
            return  # not started: the board's chatter
        col = self._index
        accel = (values[col["ax"]] * self.accel_scale, values[col["ay"]] * self.accel_scale,
                 values[col["az"]] * self.accel_scale)
        gyro = (values[col["gx"]] * self.gyro_scale, values[col["gy"]] * self.gyro_scale,
                values[col["gz"]] * self.gyro_scale)
        temp = values[col["temp"]] * self.temp_scale if "temp" in col else None
        status = int(values[col["status"]]) if "status" in col else None
        counter = int(values[col["counter"]]) % self.counter_modulus if "counter" in col else None
        if "t" in col:
            raw = round(values[col["t"]] * self.time_scale * TIME_TICK_HZ)
            if self._timebase.time_modulus:
                raw %= self._timebase.time_modulus
        else:  # time from the counter alone: unwrapped counter x period
            raw = self._counter_time(counter)
        self._release(self._timebase.push(raw, counter, (accel, gyro, temp, status)))

    def _counter_time(self, counter: int) -> int:
        if self._counter_base is None:
            unwrapped = counter
        else:
            last, unwrapped_last = self._counter_base
            unwrapped = unwrapped_last + (counter - last) % self.counter_modulus
        self._counter_base = (counter, unwrapped)
        return round(unwrapped * self._timebase.period_ticks)

    def _parse(self, line: bytes) -> list[float] | None:
        if self.prefix:
            if not line.startswith(self.prefix):
                return None
        if self.checksum == "nmea":
            body, star, cs = line.rpartition(b"*")
            if not star or len(cs) != 2:
                return None
            try:
                want = int(cs, 16)
            except ValueError:
                return None
            if nmea_checksum(body[1:] if body.startswith(b"$") else body) != want:
                self.stats.checksum_errors += 1
                return None
            line = body
        line = line[len(self.prefix):]
        fields = line.split(self.delimiter.encode("ascii")) if self.delimiter else line.split()
        if len(fields) != len(self.columns):
            return None
        try:
            values = [0.0 if c == "-" else float(f) for c, f in zip(self.columns, fields)]
        except ValueError:
            return None
        if not all(math.isfinite(v) for v in values):
            return None
        return values

    def _release(self, decided) -> None:
        for (accel, gyro, temp, status), ticks, counter in decided:
            self._queue.append(ImuSample(ticks / TIME_TICK_HZ, accel, gyro, temp, counter, status))
