"""An emulated line-based serial IMU board (ASCII/CSV lines) on a pty: what drivers.line_serial reads.

Configured with the board settings the driver takes (``columns``, ``delimiter``, ``prefix``, ``checksum``,
scales, ``time_scale``, ``time_wrap``, ``counter_modulus``, ``rates``, ``rate_command``, ``start_command``,
``stop_command``, ``ack``), written out independently of the driver: sample k of a stream is taken at board
time ``k / (rate (1 + odr_error))`` s from the start (``odr_error``: the sensor's output rate off its nominal
value, as MEMS parts are), the ``t`` column is the board clock at that instant in ``time_scale`` units (rounded
to whole units, wrapped at ``time_wrap``), the counter counts samples (wrapped at ``counter_modulus``).
Values are ``source(t)`` (m/s^2, rad/s, deg C) divided by the scales and written with ``decimals`` digits.
Commands are lines; the board answers each known one with ``ack`` (when set) and ignores the rest. With
``start_command`` it streams only after it; ``streaming`` says whether it streams from power-up.

Faults: ``corrupt_time_every(n)`` (every n-th line's time is wrong while its checksum is right),
``drop_samples``, ``inject_garbage``, ``stall``. ``talk_first`` (default: a board without a start command): it
streams before the host has said anything. Backpressure: new lines are made only while less than 64 KiB wait
to be written, so a host that falls behind a fast virtual clock gets every sample later, never a gap.
"""

from __future__ import annotations

import os
import pty
import select
import threading
import time
import tty
from typing import Iterable

import numpy as np


def _xor(body: bytes) -> int:
    x = 0
    for b in body:
        x ^= b
    return x


class LineSerialEmulator:
    """A board on a pty (the emulator holds the master; ``path`` is what a driver opens)."""

    BOARD_OPTIONS = ("columns", "delimiter", "prefix", "checksum", "accel_scale", "gyro_scale", "temp_scale",
                     "time_scale", "time_wrap", "counter_modulus", "rates", "rate_command", "start_command",
                     "stop_command", "ack")

    def __init__(self, source, clock, *, columns=("t", "ax", "ay", "az", "gx", "gy", "gz"), delimiter=",",
                 prefix="", checksum="none", accel_scale=1.0, gyro_scale=1.0, temp_scale=1.0, time_scale=1.0,
                 time_wrap=None, counter_modulus=1 << 32, rates=(100,), rate_command=None, start_command=None,
                 stop_command=None, ack=None, rate_hz: float | None = None, streaming: bool | None = None,
                 odr_error: float = 0.0, decimals: int = 6, banner: str = "", poll_wall_s: float = 0.002,
                 talk_first: bool | None = None):
        self.source, self.clock = source, clock
        self.columns = list(columns)
        self.delimiter = delimiter if delimiter is not None else " "
        self.prefix, self.checksum = prefix, checksum
        self.scales = {"a": float(accel_scale), "g": float(gyro_scale), "temp": float(temp_scale)}
        self.time_scale, self.time_wrap = float(time_scale), time_wrap
        self.counter_modulus = int(counter_modulus)
        self.rates = [float(r) for r in rates]
        self.rate_command, self.start_command, self.stop_command, self.ack = (rate_command, start_command,
                                                                               stop_command, ack)
        self.rate_hz = float(rate_hz if rate_hz is not None else self.rates[0])
        self.streaming = (start_command is None) if streaming is None else bool(streaming)
        self.odr_error, self.decimals, self.banner = float(odr_error), int(decimals), banner
        self.poll_wall_s = poll_wall_s
        self.talk_first = (start_command is None) if talk_first is None else bool(talk_first)
        self.commands_seen: list[str] = []
        self.lines_sent = 0
        self.corrupted_counters: list[int] = []
        self.dropped_counters: list[int] = []
        self._lock = threading.Lock()
        self._corrupt_every: int | None = None
        self._drop: set[int] = set()
        self._garbage = bytearray()
        self._stall_until: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.path: str | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        master, slave = pty.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.path = os.ttyname(slave)
        self._rx, self._out = bytearray(), bytearray()
        self._heard = self.talk_first
        self._t_power = self.clock.now()
        self._begin_stream()
        if self.banner:
            self._out += self.banner.encode("ascii") + b"\r\n"
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="line-imu-emulator", daemon=True)
        self._thread.start()
        return self.path

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        for fd in (getattr(self, "_master", None), getattr(self, "_slave", None)):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ faults
    def corrupt_time_every(self, n: int | None) -> None:
        """Every n-th line (sample indices n-1, 2n-1, ... of a stream) carries a wrong time (+ 1000 units)
        with its checksum computed over the wrong line, so that only a time check can catch it."""
        with self._lock:
            self._corrupt_every = None if n is None else int(n)

    def drop_samples(self, indices: Iterable[int]) -> None:
        with self._lock:
            self._drop.update(int(i) for i in indices)

    def inject_garbage(self, data: bytes) -> None:
        with self._lock:
            self._garbage += data

    def stall(self, duration_s: float | None = None) -> None:
        with self._lock:
            self._stall_until = float("inf") if duration_s is None else self.clock.now() + duration_s

    # ------------------------------------------------------------------ stream
    def _begin_stream(self) -> None:
        self._t0 = self.clock.now()
        self._k = 0

    def _line(self, k: int, values: dict) -> bytes:
        fields = []
        for c in self.columns:
            if c == "-":
                fields.append("0")
            elif c in ("counter", "status"):
                fields.append(str(int(values[c])))
            elif c == "t":
                fields.append(str(int(values["t"])))
            else:
                fields.append(f"{values[c]:.{self.decimals}f}")
        body = self.prefix + self.delimiter.join(fields)
        if self.checksum == "nmea":
            raw = body.encode("ascii")
            body += f"*{_xor(raw[1:] if raw.startswith(b'$') else raw):02X}"
        return body.encode("ascii") + b"\r\n"

    def _due_lines(self) -> bytes:
        rate = self.rate_hz * (1.0 + self.odr_error)
        k_end = int(np.floor((self.clock.now() - self._t0) * rate + 1e-9)) + 1
        k_end = min(k_end, self._k + 2000)
        if k_end <= self._k:
            return b""
        ks = np.arange(self._k, k_end)
        t_board = self._t0 - self._t_power + ks / rate  # board clock, s since power-up
        accel, gyro, temp = self.source(self._t0 + ks / rate)
        accel, gyro = np.asarray(accel, float).reshape(-1, 3), np.asarray(gyro, float).reshape(-1, 3)
        temp = np.broadcast_to(np.asarray(temp, float), (len(ks),))
        with self._lock:
            every, drop = self._corrupt_every, self._drop
            stalled = self._stall_until is not None and self.clock.now() < self._stall_until
        out = bytearray()
        for j, k in enumerate(ks.tolist()):
            counter = k % self.counter_modulus
            if stalled or k in drop:
                if not stalled:
                    self.dropped_counters.append(counter)
                continue
            t_units = round(t_board[j] / self.time_scale)
            if every and (k + 1) % every == 0:
                t_units += 1000
                self.corrupted_counters.append(counter)
            if self.time_wrap:
                t_units %= int(self.time_wrap)
            values = {"t": t_units, "counter": counter, "status": 0, "temp": temp[j] / self.scales["temp"]}
            for axis, name in enumerate("xyz"):
                values["a" + name] = accel[j, axis] / self.scales["a"]
                values["g" + name] = gyro[j, axis] / self.scales["g"]
            out += self._line(k, values)
            self.lines_sent += 1
        self._k = k_end
        return bytes(out)

    def _handle(self, line: str) -> bytes:
        self.commands_seen.append(line)
        known = False
        if self.rate_command:
            head = self.rate_command.split("{")[0]
            if line.startswith(head.strip()) and head.strip():
                try:
                    rate = float(line[len(head.strip()):].strip())
                except ValueError:
                    rate = None
                if rate in self.rates:
                    self.rate_hz = rate
                    self._begin_stream()
                    known = True
        if self.start_command and line == self.start_command.strip():
            self.streaming, known = True, True
            self._begin_stream()
        if self.stop_command and line == self.stop_command.strip():
            self.streaming, known = False, True
        return (self.ack.encode("ascii") + b"\r\n") if known and self.ack else b""

    def _serve(self) -> None:
        while not self._stop.is_set():
            master = self._master
            try:
                r, _, _ = select.select([master], [master] if self._out else [], [], self.poll_wall_s)
                if r:
                    data = os.read(master, 4096)
                    if data:
                        self._heard = True
                        self._rx += data
                while b"\n" in self._rx:
                    line, _, rest = bytes(self._rx).partition(b"\n")
                    self._rx[:] = rest
                    self._out += self._handle(line.strip().decode("ascii", "replace"))
                with self._lock:
                    stalled = self._stall_until is not None and self.clock.now() < self._stall_until
                    garbage, self._garbage = bytes(self._garbage), bytearray()
                self._out += garbage
                if self.streaming and len(self._out) < 1 << 16:
                    lines = self._due_lines()
                    if not stalled and (self._heard or self.talk_first):
                        self._out += lines
                if self._out:
                    try:
                        n = os.write(master, self._out)
                        del self._out[:n]
                    except BlockingIOError:
                        pass
            except OSError:
                time.sleep(self.poll_wall_s)
