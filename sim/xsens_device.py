"""Emulated Xsens MTi: Xbus (MTData2) on a pty, and MTi CAN frames on a python-can bus.

The emulator is an *independent* implementation of protocols.md sections 1 and 2 (its own framing and a
vectorised numpy encoder; it does not use ``drivers.xbus``), so the driver tests check two implementations
against each other and both against the golden frames.

Samples come from ``source(t_s) -> (accel (N,3) m/s^2, gyro (N,3) rad/s, temp (N,) deg C)``, e.g.
``sim.physics.World.imu_raw``, evaluated at the exact sample times. Time runs on a duck-typed clock
(``now()`` s, ``sleep(s)``). Sample k of a measurement period is taken at world time
``(tick0 + floor(k * 10000 / rate)) / 10000`` s, tick0 = the first 100 us tick at or after GoToMeasurement;
SampleTimeFine is that tick count (plus ``sample_time_offset_ticks``) modulo 2^32. With the default offset 0
the device clock therefore *is* the clock's time line, and a driver's sample times equal world times. Every
sample up to ``clock.now()`` is emitted, in bursts when the clock runs fast (VirtualClock(speed=50)); none is
ever skipped unless a fault says so. ``source`` must accept non-decreasing times only (World.imu_raw draws
noise), so give the serial and the CAN side separate sources.

Faults on request: corrupted frames and dropped frames (by sample index of the measurement period, with the
PacketCounter values recorded for the tests), checksum-valid corruption of every Nth frame
(``corrupt_valid_every``: two byte errors that cancel in the 8-bit checksum, in SampleTimeFine, PacketCounter or
a data value), garbage bytes, a stall, a disconnect (the pty goes away; a
reconnect makes a new one behind the same ``link_path``), clipping (sensor ranges), and a baud-rate mismatch
(the host's termios speed is compared with the device's baud rate; a mismatch garbles both directions).

Backpressure: new samples are encoded only while less than ``backpressure_bytes`` wait to be written. A host
that falls behind a fast virtual clock therefore gets every sample later, never a gap (a real line is paced
by its baud rate instead; the emulated one runs as fast as the pty and the host allow).
"""

from __future__ import annotations

import errno
import os
import pty
import select
import struct
import tempfile
import termios
import threading
import time
import tty
from typing import Callable, Iterable

import numpy as np

Source = Callable[[np.ndarray], tuple]

TICKS_PER_S = 10_000
STANDARD_GRAVITY = 9.80665

# Xbus message identifiers (protocols.md 1.2)
MID_REQ_DID, MID_REQ_FW_REV, MID_BAUDRATE, MID_REQ_PRODUCT_CODE = 0x00, 0x12, 0x18, 0x1C
MID_GOTO_MEASUREMENT, MID_GOTO_CONFIG, MID_MT_DATA2 = 0x10, 0x30, 0x36
MID_WAKEUP, MID_WAKEUP_ACK, MID_RESET, MID_ERROR = 0x3E, 0x3F, 0x40, 0x42
MID_OUTPUT_CONFIGURATION = 0xC0
ERR_INVALID_PERIOD, ERR_INVALID_MESSAGE, ERR_BAUDRATE_INVALID, ERR_INVALID_PARAM = 3, 4, 32, 33

BAUD_CODES = {0x00: 460800, 0x01: 230400, 0x02: 115200, 0x04: 57600, 0x05: 38400, 0x07: 19200, 0x09: 9600,
              0x0B: 4800, 0x0C: 2000000, 0x0D: 4000000, 0x0E: 3500000, 0x0A: 921600, 0x80: 921600}
_RATE_TO_CODE = {rate: code for code, rate in BAUD_CODES.items() if code != 0x0A}

# MTData2 items the emulator can output (type with the format bits clear) and values per packet
XDI_PACKET_COUNTER, XDI_SAMPLE_TIME_FINE, XDI_SAMPLE_TIME_COARSE = 0x1020, 0x1060, 0x1070
XDI_ACC, XDI_ACC_HR, XDI_DELTA_V, XDI_GYR, XDI_GYR_HR, XDI_DELTA_Q = 0x4020, 0x4040, 0x4010, 0x8020, 0x8040, 0x8030
XDI_TEMPERATURE, XDI_STATUS_BYTE, XDI_STATUS_WORD = 0x0810, 0xE010, 0xE020
_FLOAT_ITEMS = {XDI_ACC: 3, XDI_ACC_HR: 3, XDI_DELTA_V: 3, XDI_GYR: 3, XDI_GYR_HR: 3, XDI_DELTA_Q: 4,
                XDI_TEMPERATURE: 1}
_INT_ITEMS = {XDI_PACKET_COUNTER: ">u2", XDI_SAMPLE_TIME_FINE: ">u4", XDI_SAMPLE_TIME_COARSE: ">u4",
              XDI_STATUS_BYTE: "u1", XDI_STATUS_WORD: ">u4"}
_ALWAYS = (XDI_PACKET_COUNTER, XDI_SAMPLE_TIME_FINE, XDI_STATUS_WORD)  # frequency forced to 0xFFFF (1.4)

STATUS_SELF_TEST_OK = 1 << 0
CLIP_ACC_BITS = (1 << 8, 1 << 9, 1 << 10)
CLIP_GYR_BITS = (1 << 11, 1 << 12, 1 << 13)
STATUS_CLIPPING_DETECTED = 1 << 19

DEFAULT_OUTPUT = [(XDI_PACKET_COUNTER, 0xFFFF), (XDI_SAMPLE_TIME_FINE, 0xFFFF), (XDI_ACC, 100), (XDI_GYR, 100),
                  (XDI_TEMPERATURE, 100), (XDI_STATUS_WORD, 0xFFFF)]


def xbus_frame(mid: int, data: bytes = b"", bid: int = 0xFF) -> bytes:
    """One Xbus frame (protocols.md 1.1), written out independently of drivers.xbus."""
    n = len(data)
    head = bytes((bid, mid, n)) if n < 255 else bytes((bid, mid, 0xFF, n >> 8, n & 0xFF))
    body = head + bytes(data)
    return b"\xfa" + body + bytes(((256 - sum(body) % 256) % 256,))


# ----------------------------------------------------------------------------------------------- sensor
class SensorModel:
    """Source + full-scale ranges: a block of samples at exact ticks, saturated, with clipping flags.

    ``accel_range_m_s2``/``gyro_range_rad_s``: full scale (defaults: MTi-630, 10 g and 2000 deg/s). A value at
    or beyond full scale is output at full scale with its clipping bit set (xsstatusflag.h, protocols.md 1.7).
    """

    def __init__(self, source: Source, accel_range_m_s2: float = 10 * STANDARD_GRAVITY,
                 gyro_range_rad_s: float = np.radians(2000.0)):
        self.source = source
        self.accel_range_m_s2 = float(accel_range_m_s2)
        self.gyro_range_rad_s = float(gyro_range_rad_s)
        self._lock = threading.Lock()

    def set_ranges(self, accel_m_s2: float | None = None, gyro_rad_s: float | None = None) -> None:
        with self._lock:
            if accel_m_s2 is not None:
                self.accel_range_m_s2 = float(accel_m_s2)
            if gyro_rad_s is not None:
                self.gyro_range_rad_s = float(gyro_rad_s)

    def block(self, ticks: np.ndarray):
        """(accel (N,3), gyro (N,3), temp (N,), status u32 (N,)) at world times ticks / 10000 s."""
        accel, gyro, temp = self.source(ticks / TICKS_PER_S)
        n = len(ticks)
        accel = np.array(accel, float).reshape(n, 3)
        gyro = np.array(gyro, float).reshape(n, 3)
        temp = np.broadcast_to(np.asarray(temp, float), (n,)).copy()
        with self._lock:
            ra, rg = self.accel_range_m_s2, self.gyro_range_rad_s
        status = np.full(n, STATUS_SELF_TEST_OK, np.uint32)
        for values, limit, bits in ((accel, ra, CLIP_ACC_BITS), (gyro, rg, CLIP_GYR_BITS)):
            clipped = np.abs(values) >= limit
            np.clip(values, -limit, limit, out=values)
            for axis in range(3):
                status[clipped[:, axis]] |= np.uint32(bits[axis] | STATUS_CLIPPING_DETECTED)
        return accel, gyro, temp, status


def _grid_count(elapsed_ticks: int, rate_hz: int) -> int:
    """Number of sample indices k >= 0 with floor(k * 10000 / rate) <= elapsed_ticks."""
    if elapsed_ticks < 0:
        return 0
    return ((elapsed_ticks + 1) * rate_hz - 1) // TICKS_PER_S + 1


def _grid_ticks(tick0: int, rate_hz: int, k0: int, k1: int) -> np.ndarray:
    k = np.arange(k0, k1, dtype=np.int64)
    return tick0 + (k * TICKS_PER_S) // rate_hz


# ----------------------------------------------------------------------------------------------- MTData2 encoder
class _Mtdata2Encoder:
    """Vectorised MTData2 frames for one output configuration: one numpy record per frame."""

    def __init__(self, items: list[tuple[int, int]], rate_hz: int):
        self.items = items
        self.dt = 1.0 / rate_hz
        fields = [("pre", "u1"), ("bid", "u1"), ("mid", "u1"), ("len", "u1")]
        payload = 0
        self._layout = []  # (name, type, format) in frame order
        for idx, (xdi, _) in enumerate(items):
            key, fmt = xdi & 0xF8F0, xdi & 0x3
            fields.append((f"h{idx}", "S3"))
            if key in _INT_ITEMS:
                dt = np.dtype(_INT_ITEMS[key])
                fields.append((f"v{idx}", dt))
                size = dt.itemsize
            else:
                count = _FLOAT_ITEMS[key]
                if fmt == 0:
                    fields.append((f"v{idx}", ">f4", (count,)))
                elif fmt == 3:
                    fields.append((f"v{idx}", ">f8", (count,)))
                elif fmt == 1:
                    fields.append((f"v{idx}", ">i4", (count,)))
                else:
                    fields.append((f"v{idx}", [("frac", ">u4"), ("int", ">i2")], (count,)))
                size = count * (4, 4, 6, 8)[fmt]
            self._layout.append((idx, xdi, key, fmt, size))
            payload += 3 + size
        if payload > 254:
            raise ValueError(f"output configuration of {payload} payload bytes; the emulator sends standard frames")
        fields.append(("cs", "u1"))
        self.dtype = np.dtype(fields)
        self.payload_bytes = payload
        self.frame_bytes = self.dtype.itemsize

    def byte_offsets(self, field: str) -> list[int]:
        """Byte offsets in a frame of ``field``: ``sample_time_fine``, ``packet_counter`` or ``data`` (the float
        values)."""
        keys = {"sample_time_fine": (XDI_SAMPLE_TIME_FINE,), "packet_counter": (XDI_PACKET_COUNTER,),
                "data": tuple(_FLOAT_ITEMS)}[field]
        out = []
        for idx, xdi, key, fmt, size in self._layout:
            if key in keys:
                start = self.dtype.fields[f"v{idx}"][1]
                out += range(start, start + size)
        if len(out) < 2:
            raise ValueError(f"the output configuration has no {field} to corrupt")
        return out

    def encode(self, counter, stf, accel, gyro, temp, status) -> np.ndarray:
        n = len(counter)
        rec = np.zeros(n, self.dtype)
        rec["pre"], rec["bid"], rec["mid"], rec["len"] = 0xFA, 0xFF, MID_MT_DATA2, self.payload_bytes
        for idx, xdi, key, fmt, size in self._layout:
            rec[f"h{idx}"] = bytes((xdi >> 8, xdi & 0xFF, size))
            if key == XDI_PACKET_COUNTER:
                rec[f"v{idx}"] = counter
            elif key == XDI_SAMPLE_TIME_FINE:
                rec[f"v{idx}"] = stf
            elif key == XDI_SAMPLE_TIME_COARSE:
                rec[f"v{idx}"] = stf // TICKS_PER_S
            elif key == XDI_STATUS_WORD:
                rec[f"v{idx}"] = status
            elif key == XDI_STATUS_BYTE:
                rec[f"v{idx}"] = status & 0xFF
            else:
                values = {XDI_ACC: accel, XDI_ACC_HR: accel, XDI_GYR: gyro, XDI_GYR_HR: gyro,
                          XDI_TEMPERATURE: temp[:, None], XDI_DELTA_V: accel * self.dt,
                          XDI_DELTA_Q: None}[key]
                if key == XDI_DELTA_Q:  # exp(1/2 w dt) (protocols.md 1.8)
                    angle = np.linalg.norm(gyro, axis=1) * self.dt
                    axis = gyro / np.where(angle > 0, angle / self.dt, 1.0)[:, None]
                    values = np.column_stack([np.cos(angle / 2), np.sin(angle / 2)[:, None] * axis])
                self._put(rec, f"v{idx}", fmt, values)
        raw = rec.view(np.uint8).reshape(n, self.frame_bytes)
        rec["cs"] = (-raw[:, 1:-1].sum(axis=1, dtype=np.int64)) & 0xFF
        return rec

    @staticmethod
    def _put(rec, name, fmt, values):
        if fmt in (0, 3):
            rec[name] = values
        elif fmt == 1:  # 12.20
            rec[name] = np.clip(np.round(values * 2.0**20), -(2**31), 2**31 - 1).astype(np.int64)
        else:  # 16.32: u32 fraction, then i16 integer part
            i48 = np.clip(np.round(values * 2.0**32), -(2**47), 2**47 - 1).astype(np.int64)
            rec[name]["frac"] = i48 & 0xFFFFFFFF
            rec[name]["int"] = i48 >> 32


# ----------------------------------------------------------------------------------------------- Xbus device
class XsensSerialEmulator:
    """An MTi on a pty: the emulator holds the master side; ``path`` is the port a driver opens.

    ``device_id`` (u32, the serial number shown as 8 hex digits), ``product_code`` and ``firmware`` answer
    ReqDID, ReqProductCode and ReqFWRev. ``power_on``: the state after power-up without a WakeUpAck,
    ``"measurement"`` (a real MTi streams its stored configuration) or ``"config"``. Nothing is sent before the
    host has written its first bytes (pyserial flushes input on open). ``link_path``: a symlink kept pointing at
    the current pty (like /dev/serial/by-id), so a driver can reopen after ``disconnect()``/``reconnect()``.

    Baud rate, as on a real MTi: ``baudrate`` is the device's UART rate (explicit state: a pty has none; the
    host's termios speed is compared with it and a mismatch garbles both directions). SetBaudrate (0x18) is
    acknowledged at the current rate and stored; it takes effect at the next Reset or power-up. Reset (0x40)
    is acknowledged at the old rate, then the device boots for ``boot_s`` (clock s; it hears nothing), sends
    WakeUp at the new rate and stays in Config only if a WakeUpAck comes within 0.5 s. ``max_baudrate``: the
    fastest rate the device takes (faster: Error BaudrateInvalid); ``ignores_baudrate_change``: a fault, the
    device acknowledges SetBaudrate but comes back from the reset at its old rate.

    ``corrupt_valid_every``, ``corrupt_valid_field``, ``corrupt_valid_seed``: as :meth:`corrupt_valid_every`,
    from power-up (checksum-valid corrupted frames: the reliability fault matrix uses ``corrupt_valid_every=500``).
    """

    def __init__(self, source: Source, clock, *, device_id: int = 0x03700001, product_code: str = "MTi-630-SIM",
                 firmware: tuple[int, int, int] = (1, 12, 0), baudrate: int = 115200, power_on: str = "measurement",
                 output: list[tuple[int, int]] | None = None, sample_time_offset_ticks: int = 0,
                 max_rate_hz: int = 2000, link_path: str | None = None, poll_wall_s: float = 0.002,
                 backpressure_bytes: int = 1 << 16, max_outbox_bytes: int = 8 << 20,
                 corrupt_valid_every: int | None = None, corrupt_valid_field: str = "sample_time_fine",
                 corrupt_valid_seed: int = 0, max_baudrate: int = 4_000_000, ignores_baudrate_change: bool = False,
                 boot_s: float = 0.05, **ranges):
        if power_on not in ("measurement", "config"):
            raise ValueError(f"power_on must be 'measurement' or 'config', got {power_on!r}")
        if baudrate not in _RATE_TO_CODE:
            raise ValueError(f"baudrate {baudrate} has no Xbus baud code; expected one of {sorted(_RATE_TO_CODE)}")
        self.sensor = SensorModel(source, **ranges)
        self.clock = clock
        self.device_id = int(device_id) & 0xFFFFFFFF
        self.product_code = product_code
        self.firmware = firmware
        self.baudrate = baudrate
        self._pending_baudrate: int | None = None
        self.max_baudrate = int(max_baudrate)
        self.ignores_baudrate_change = bool(ignores_baudrate_change)
        self.boot_s = float(boot_s)
        self.baudrate_history: list[int] = [baudrate]  # the rate after each reset or power-up
        self.power_on = power_on
        self.output = list(output or DEFAULT_OUTPUT)
        self.sample_time_offset_ticks = int(sample_time_offset_ticks)
        self.max_rate_hz = int(max_rate_hz)
        self.link_path = link_path
        self._own_dir: str | None = None  # a directory made for the link, removed on close
        self.poll_wall_s = poll_wall_s
        self.backpressure_bytes = backpressure_bytes
        self.max_outbox_bytes = max_outbox_bytes
        # what the tests look at
        self.corrupted_counters: list[int] = []
        self.valid_corrupted_counters: list[int] = []  # true PacketCounter of each checksum-valid corrupted frame
        self.dropped_counters: list[int] = []
        self.frames_sent = 0
        self.outbox_overflow_bytes = 0
        self.commands_seen: list[int] = []
        self.frames_received: list[bytes] = []  # every valid host frame, as it came (golden-frame tests)
        # fault requests (sample indices within the current measurement period)
        self._lock = threading.RLock()  # reconnect() powers up under it
        self._corrupt: set[int] = set()
        self._drop: set[int] = set()
        self._garbage = bytearray()
        self._stall_until: float | None = None
        self._valid_every: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._master = self._slave = None
        self.path: str | None = None
        if corrupt_valid_every:
            self.corrupt_valid_every(corrupt_valid_every, corrupt_valid_field, corrupt_valid_seed)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Create the pty, power the device up and serve; returns the port path for the driver."""
        self._open_pty()
        self._power_up()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="xsens-emulator", daemon=True)
        self._thread.start()
        return self.path

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self._close_pty()
        if self.link_path and os.path.islink(self.link_path):
            os.unlink(self.link_path)
        if self._own_dir:
            try:
                os.rmdir(self._own_dir)
            except OSError:
                pass

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    def _open_pty(self) -> None:
        master, slave = pty.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        port = os.ttyname(slave)
        if self.link_path:
            tmp = self.link_path + ".new"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(port, tmp)
            os.replace(tmp, self.link_path)
            self.path = self.link_path
        else:
            self.path = port

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def _apply_stored_baudrate(self) -> None:
        """A reset or power-up: the stored SetBaudrate takes effect (unless the fault says otherwise)."""
        if self._pending_baudrate and not self.ignores_baudrate_change:
            self.baudrate = self._pending_baudrate
        self._pending_baudrate = None
        self.baudrate_history.append(self.baudrate)

    def _power_up(self) -> None:
        if self._pending_baudrate:
            self._apply_stored_baudrate()
        self._rx = bytearray()
        self._outbox = bytearray()
        self._heard_host = False
        self._boot_until: float | None = None
        self._awaiting_wakeup_ack_until: float | None = None
        self.state = "config" if self.power_on == "config" else "measurement"
        self._counter = 0
        if self.state == "measurement":
            self._begin_measurement()

    # ------------------------------------------------------------------ faults
    def corrupt_samples(self, indices: Iterable[int]) -> None:
        """Flip a payload byte of the frames of these sample indices (counted from 0 at GoToMeasurement; asked
        in Config, they apply to the next measurement period). Each request is used once."""
        with self._lock:
            self._corrupt.update(int(i) for i in indices)

    VALID_CORRUPTION_FIELDS = ("sample_time_fine", "packet_counter", "data")

    def corrupt_valid_every(self, n: int | None, field: str = "sample_time_fine", seed: int = 0) -> None:
        """Corrupt every ``n``-th MTData2 frame (sample indices n-1, 2n-1, ... of each measurement period) so
        that its checksum still passes: one byte gains d and another loses d (mod 256), so the 8-bit sum is
        unchanged (the 1-in-256 corrupted frame no checksum catches). ``field``: ``"sample_time_fine"`` (two
        bytes of the u32: the time is off by at least 255 ticks), ``"packet_counter"`` (both bytes of the u16)
        or ``"data"`` (two bytes of the accelerations, rates and temperature: a wrong value no time check can
        see). The bytes and d are drawn from ``seed``; the true PacketCounter of each such frame goes to
        ``valid_corrupted_counters``. ``n=None`` stops it."""
        if field not in self.VALID_CORRUPTION_FIELDS:
            raise ValueError(f"corrupt_valid_every: field must be one of {self.VALID_CORRUPTION_FIELDS}, "
                             f"got {field!r}")
        if n is not None and int(n) < 1:
            raise ValueError(f"corrupt_valid_every: n must be >= 1 (or None), got {n!r}")
        with self._lock:
            self._valid_every = None if n is None else int(n)
            self._valid_field = field
            self._valid_rng = np.random.default_rng(seed)

    def drop_samples(self, indices: Iterable[int]) -> None:
        """Do not send these samples (indices as for ``corrupt_samples``); the PacketCounter still advances, as
        after a lost frame."""
        with self._lock:
            self._drop.update(int(i) for i in indices)

    def inject_garbage(self, data: bytes) -> None:
        """Send these bytes before the next frame."""
        with self._lock:
            self._garbage += data

    def stall(self, duration_s: float | None = None) -> None:
        """Send nothing and answer nothing from now for ``duration_s`` (clock s; None: until ``resume``).
        Samples that fall in the stall are lost (the counter advances)."""
        with self._lock:
            self._stall_until = float("inf") if duration_s is None else self.clock.now() + duration_s

    def resume(self) -> None:
        with self._lock:
            self._stall_until = None

    def set_ranges(self, accel_m_s2: float | None = None, gyro_rad_s: float | None = None) -> None:
        """Change the full-scale ranges (m/s^2, rad/s): values beyond them clip and are flagged."""
        self.sensor.set_ranges(accel_m_s2, gyro_rad_s)

    def disconnect(self) -> None:
        """The cable is pulled: the pty goes away (the driver's reads fail) and so does ``link_path``, as udev
        removes a /dev/serial/by-id link (the freed /dev/pts number may soon belong to another program)."""
        with self._lock:
            master, slave = self._master, self._slave
            self._master = self._slave = None
            if self.link_path and os.path.islink(self.link_path):
                os.unlink(self.link_path)
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)

    def reconnect(self) -> str:
        """The device is plugged in again (a new pty, behind ``link_path`` if given) and powers up."""
        with self._lock:
            self._open_pty()
            self._power_up()
        return self.path

    @property
    def next_sample_index(self) -> int:
        """Index (from 0 at GoToMeasurement) of the next sample the device will take; fault requests such as
        ``drop_samples(range(k + 300, k + 310))`` count in it. By the clock: a loaded host's emulator thread
        may not have sent the samples already due, but the device took them."""
        with self._lock:
            if self.state != "measurement":
                return self._k_next
            now_ticks = int(np.floor(self.clock.now() * TICKS_PER_S + 1e-6))
            return max(self._k_next, _grid_count(now_ticks - self._tick0, self._rate_hz))

    # ------------------------------------------------------------------ measurement
    def _rate(self) -> int:
        explicit = [f for x, f in self.output if f not in (0, 0xFFFF)]
        return max(explicit) if explicit else self.max_rate_hz

    def _begin_measurement(self) -> None:
        rate = self._rate()
        applied = [(x, f if f in (0, 0xFFFF) else rate) for x, f in self.output]
        self._encoder = _Mtdata2Encoder(applied, rate)
        self._rate_hz = rate
        self._tick0 = int(np.ceil(self.clock.now() * TICKS_PER_S - 1e-6))
        self._k_next = 0
        self.state = "measurement"

    def _due_frames(self, max_frames: int = 4000) -> bytes:
        now_ticks = int(np.floor(self.clock.now() * TICKS_PER_S + 1e-6))
        k_end = min(_grid_count(now_ticks - self._tick0, self._rate_hz), self._k_next + max_frames)
        if k_end <= self._k_next:
            return b""
        k0 = self._k_next
        self._k_next = k_end
        ticks = _grid_ticks(self._tick0, self._rate_hz, k0, k_end)
        accel, gyro, temp, status = self.sensor.block(ticks)
        counter = (self._counter + np.arange(k_end - k0)) & 0xFFFF
        self._counter = (self._counter + k_end - k0) & 0xFFFF
        stf = (ticks + self.sample_time_offset_ticks) & 0xFFFFFFFF
        rec = self._encoder.encode(counter, stf, accel, gyro, temp, status)
        with self._lock:  # a fault request is used once
            drop = {k for k in self._drop if k0 <= k < k_end}
            corrupt = {k for k in self._corrupt if k0 <= k < k_end}
            self._drop -= drop
            self._corrupt -= corrupt
            stalled = self._stall_until is not None and self.clock.now() < self._stall_until
            every = self._valid_every
            valid = [k for k in range(k0 + (-(k0 + 1)) % every, k_end, every)] if every else []
        if stalled:
            drop = set(range(k0, k_end))
        if not drop and not corrupt and not valid:
            self.frames_sent += len(rec)
            return rec.tobytes()
        raw = rec.view(np.uint8).reshape(len(rec), -1).copy()
        if valid:
            offsets = self._encoder.byte_offsets(self._valid_field)
            with self._lock:
                rng = self._valid_rng
                picks = [(rng.choice(offsets, 2, replace=False), int(rng.integers(1, 256))) for _ in valid]
            for k, ((a, b), d) in zip(valid, picks):
                if k in drop:
                    continue
                raw[k - k0, a] = (int(raw[k - k0, a]) + d) & 0xFF  # + d here, - d there: the same 8-bit sum
                raw[k - k0, b] = (int(raw[k - k0, b]) - d) & 0xFF
                self.valid_corrupted_counters.append(int(counter[k - k0]))
        for k in sorted(corrupt - drop):
            raw[k - k0, 8] ^= 0x5A  # inside the payload: the checksum no longer matches
            self.corrupted_counters.append(int(counter[k - k0]))
        keep = np.ones(len(rec), bool)
        for k in drop:
            keep[k - k0] = False
            if not stalled:
                self.dropped_counters.append(int(counter[k - k0]))
        self.frames_sent += int(keep.sum())
        return raw[keep].tobytes()

    # ------------------------------------------------------------------ commands
    def _handle(self, mid: int, data: bytes) -> bytes:
        """The reply to one host message (b'' for none)."""
        self.commands_seen.append(mid)
        if mid == MID_WAKEUP_ACK:
            if self._awaiting_wakeup_ack_until is not None:
                self._awaiting_wakeup_ack_until = None
                self.state = "config"
            return b""
        if self.state in ("waking", "booting"):
            return b""
        if mid == MID_GOTO_CONFIG:
            self.state = "config"
            return xbus_frame(mid + 1)
        if self.state == "measurement":
            return xbus_frame(MID_ERROR, bytes((ERR_INVALID_MESSAGE,)))
        if mid == MID_GOTO_MEASUREMENT:
            self._begin_measurement()
            return xbus_frame(mid + 1)
        if mid == MID_REQ_DID:
            return xbus_frame(mid + 1, struct.pack(">I", self.device_id))
        if mid == MID_REQ_PRODUCT_CODE:
            return xbus_frame(mid + 1, self.product_code.encode("ascii").ljust(20, b"\0"))
        if mid == MID_REQ_FW_REV:
            return xbus_frame(mid + 1, bytes(self.firmware) + struct.pack(">II", 0, 0))
        if mid == MID_BAUDRATE:
            if not data:
                return xbus_frame(mid + 1, bytes((_RATE_TO_CODE[self.baudrate],)))
            if data[0] not in BAUD_CODES or BAUD_CODES[data[0]] > self.max_baudrate:
                return xbus_frame(MID_ERROR, bytes((ERR_BAUDRATE_INVALID,)))
            self._pending_baudrate = BAUD_CODES[data[0]]  # takes effect at the next reset
            return xbus_frame(mid + 1)
        if mid == MID_RESET:
            # acknowledged at the old rate (the caller encodes it before the rate changes); then it boots
            self._apply_stored_baudrate()
            self.state = "booting"
            self._boot_until = self.clock.now() + self.boot_s
            return xbus_frame(mid + 1)
        if mid == MID_OUTPUT_CONFIGURATION:
            if not data:
                return xbus_frame(mid + 1, b"".join(struct.pack(">HH", x, f) for x, f in self.output))
            return self._set_output(data)
        return xbus_frame(MID_ERROR, bytes((ERR_INVALID_MESSAGE,)))

    def _set_output(self, data: bytes) -> bytes:
        if len(data) % 4 or len(data) > 128:
            return xbus_frame(MID_ERROR, bytes((ERR_INVALID_PARAM,)))
        items = [struct.unpack_from(">HH", data, k) for k in range(0, len(data), 4)]
        applied = []
        for xdi, freq in items:
            key = xdi & 0xF8F0
            if key not in _FLOAT_ITEMS and key not in _INT_ITEMS:
                continue  # not offered by this device: left out of the applied configuration
            if key in _ALWAYS:
                freq = 0xFFFF
            elif freq not in (0, 0xFFFF) and (freq > self.max_rate_hz or TICKS_PER_S % freq):
                return xbus_frame(MID_ERROR, bytes((ERR_INVALID_PERIOD,)))
            applied.append((xdi, freq))
        rates = {f for _, f in applied if f not in (0, 0xFFFF)}
        if len(rates) > 1:  # one output rate per device here: the highest asked applies to every item
            top = max(rates)
            applied = [(x, top if f not in (0, 0xFFFF) else f) for x, f in applied]
        self.output = applied
        return xbus_frame(MID_OUTPUT_CONFIGURATION + 1, b"".join(struct.pack(">HH", x, f) for x, f in applied))

    def _parse_commands(self) -> list[tuple[int, bytes]]:
        """Complete host frames from the receive buffer; bad checksums are skipped (resync on the next 0xFA)."""
        buf, out = self._rx, []
        while True:
            i = buf.find(0xFA)
            if i < 0:
                buf.clear()
                return out
            del buf[:i]
            if len(buf) < 4:
                return out
            n, head = buf[3], 4
            if n == 0xFF:
                if len(buf) < 6:
                    return out
                n, head = (buf[4] << 8) | buf[5], 6
            if len(buf) < head + n + 1:
                return out
            if sum(buf[1 : head + n + 1]) % 256:
                del buf[:1]
                continue
            out.append((buf[2], bytes(buf[head : head + n])))
            self.frames_received.append(bytes(buf[: head + n + 1]))
            del buf[: head + n + 1]

    # ------------------------------------------------------------------ I/O loop
    def _baud_matches(self, master: int) -> bool:
        try:
            speed = termios.tcgetattr(master)[5]
        except termios.error:
            return True
        want = getattr(termios, f"B{self.baudrate}", None)
        return want is None or speed == want

    def _serve(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                master = self._master
            if master is None:
                time.sleep(self.poll_wall_s)
                continue
            try:
                self._serve_once(master)
            except OSError as exc:
                if exc.errno in (errno.EBADF, errno.EIO):  # disconnected meanwhile
                    time.sleep(self.poll_wall_s)
                    continue
                raise

    def _serve_once(self, master: int) -> None:
        want_write = bool(self._outbox)
        r, w, _ = select.select([master], [master] if want_write else [], [], self.poll_wall_s)
        matched = self._baud_matches(master)
        with self._lock:
            stalled = self._stall_until is not None and self.clock.now() < self._stall_until
        if r:
            try:
                data = os.read(master, 65536)
            except BlockingIOError:
                data = b""
            if data:
                self._heard_host = True
                if matched and not stalled:
                    self._rx += data
        out = bytearray()
        if self._heard_host and not stalled:
            with self._lock:
                if self._garbage:
                    out += self._garbage
                    self._garbage.clear()
            if self.state == "measurement" and len(self._outbox) < self.backpressure_bytes:
                out += self._due_frames()
            for mid, data in self._parse_commands():
                out += self._handle(mid, data)
        elif self.state == "measurement" and self._heard_host and len(self._outbox) < self.backpressure_bytes:
            self._due_frames()  # samples of a stall are taken and lost
        elif self.state == "measurement":
            # nobody listening yet: samples go nowhere, keep only the most recent few as the host will see them
            self._k_next = max(self._k_next, _grid_count(
                int(self.clock.now() * TICKS_PER_S) - self._tick0, self._rate_hz) - 8)
        if self.state == "booting" and self.clock.now() >= self._boot_until:
            self._rx.clear()  # heard while booting: lost
            self._counter = 0
            self.state = "waking"  # WakeUp at the new rate; a WakeUpAck within 0.5 s keeps the device in Config
            self._awaiting_wakeup_ack_until = self.clock.now() + 0.5
            out += xbus_frame(MID_WAKEUP)
        if self._awaiting_wakeup_ack_until is not None and self.clock.now() > self._awaiting_wakeup_ack_until:
            self._awaiting_wakeup_ack_until = None  # no WakeUpAck: the power-on state, stored configuration
            if self.power_on == "measurement":
                self._begin_measurement()
            else:
                self.state = "config"
        if out:
            if not matched:  # a UART at the wrong speed turns every byte into something else
                out = bytearray((b * 37 + 11) & 0xFF for b in out)
            self._outbox += out
            if len(self._outbox) > self.max_outbox_bytes:  # nobody reads: the oldest bytes are lost
                excess = len(self._outbox) - self.max_outbox_bytes
                self.outbox_overflow_bytes += excess
                del self._outbox[:excess]
        if self._outbox:
            try:
                n = os.write(master, self._outbox)
                del self._outbox[:n]
            except BlockingIOError:
                pass


def serial_emulator_on_tempdir(source: Source, clock, **kwargs) -> XsensSerialEmulator:
    """An emulator whose port is a stable symlink in a fresh temporary directory (removed with the link)."""
    directory = tempfile.mkdtemp(prefix="xsens-")
    emulator = XsensSerialEmulator(source, clock, link_path=os.path.join(directory, "ttyMTi"), **kwargs)
    emulator._own_dir = directory
    return emulator


# ----------------------------------------------------------------------------------------------- CAN device
CAN_SAMPLE_TIME, CAN_GROUP_COUNTER, CAN_STATUS_WORD = 0x005, 0x006, 0x011
CAN_RATE_OF_TURN, CAN_ACCELERATION, CAN_TEMPERATURE = 0x032, 0x034, 0x051
CAN_ACC_LSB_M_S2, CAN_GYR_LSB_RAD_S, CAN_TEMP_LSB_C = 2.0**-8, 2.0**-9, 2.0**-8  # protocols.md section 2


def _i16_be(values: np.ndarray, lsb: float) -> tuple[np.ndarray, np.ndarray]:
    """Big-endian int16 bytes (N, 2*k) of values / lsb, saturated; and which values saturated."""
    raw = np.round(np.asarray(values, float) / lsb)
    saturated = (raw > 32767) | (raw < -32768)
    raw = np.clip(raw, -32768, 32767).astype(">i2")
    return raw.view(np.uint8).reshape(len(raw), -1), saturated


class XsensCanEmulator:
    """An MTi streaming its CAN output on a python-can ``bus`` (written with struct/numpy, not the DBC).

    Per sample, in this order: SampleTime (0x005, u32: 10 kHz ticks, or microseconds with
    ``sample_time_unit="us"``, as the DBC and xspublic have it; ``sample_time_offset_ticks`` in that unit), GroupCounter (0x006), StatusWord (0x011),
    RateOfTurn (0x032, 2^-9 rad/s), Acceleration (0x034, 2^-8 m/s^2), Temperature (0x051, 2^-8 deg C), all
    big-endian. Over CAN the device streams from power-up (its CAN output is configured over Xbus/MT Manager);
    ``rate_hz`` is that configuration. A value beyond the sensor range or the int16 range is saturated and
    flagged in the status word. Faults: ``drop_samples`` (whole groups), ``drop_frames`` (one frame of a
    group), ``stall``, ``set_ranges``.
    """

    def __init__(self, source: Source, clock, bus, *, rate_hz: int = 100, sample_time_offset_ticks: int = 0,
                 poll_wall_s: float = 0.002, sample_time_unit: str = "100us", **ranges):
        if TICKS_PER_S % int(rate_hz) or not 1 <= rate_hz <= 2000:
            raise ValueError(f"CAN output rate must divide 10000 Hz and be <= 2000 Hz, got {rate_hz}")
        if sample_time_unit not in ("100us", "us"):
            raise ValueError(f"sample_time_unit must be '100us' or 'us', got {sample_time_unit!r}")
        self.sample_time_scale = 100 if sample_time_unit == "us" else 1  # SampleTime units per 100 us tick
        self.sensor = SensorModel(source, **ranges)
        self.clock, self.bus = clock, bus
        self.rate_hz = int(rate_hz)
        self.sample_time_offset_ticks = int(sample_time_offset_ticks)
        self.poll_wall_s = poll_wall_s
        self._lock = threading.Lock()
        self._drop: set[int] = set()
        self._drop_frames: dict[int, set[int]] = {}
        self._stall_until: float | None = None
        self.dropped_counters: list[int] = []
        self.groups_sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "XsensCanEmulator":
        self._tick0 = int(np.ceil(self.clock.now() * TICKS_PER_S - 1e-6))
        self._k_next = 0
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="xsens-can-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def drop_samples(self, indices: Iterable[int]) -> None:
        with self._lock:
            self._drop.update(int(i) for i in indices)

    def drop_frames(self, can_id: int, indices: Iterable[int]) -> None:
        """Lose the ``can_id`` frame of these samples (the rest of each group is sent)."""
        with self._lock:
            self._drop_frames.setdefault(int(can_id), set()).update(int(i) for i in indices)

    def stall(self, duration_s: float | None = None) -> None:
        with self._lock:
            self._stall_until = float("inf") if duration_s is None else self.clock.now() + duration_s

    def set_ranges(self, accel_m_s2: float | None = None, gyro_rad_s: float | None = None) -> None:
        self.sensor.set_ranges(accel_m_s2, gyro_rad_s)

    def _serve(self) -> None:
        import can  # only the CAN side needs python-can

        while not self._stop.is_set():
            now_ticks = int(np.floor(self.clock.now() * TICKS_PER_S + 1e-6))
            # bursts of at most 200 samples, so that the receivers' threads run in between
            k_end = min(_grid_count(now_ticks - self._tick0, self.rate_hz), self._k_next + 200)
            if k_end > self._k_next:
                for msg in self._frames(can, self._k_next, k_end):
                    try:
                        self.bus.send(msg)
                    except can.CanError:
                        pass  # a bus error loses the frame, as on a real bus
                self._k_next = k_end
                time.sleep(0)
            else:
                time.sleep(self.poll_wall_s)

    def _frames(self, can, k0: int, k1: int):
        ticks = _grid_ticks(self._tick0, self.rate_hz, k0, k1)
        accel, gyro, temp, status = self.sensor.block(ticks)
        acc_b, acc_sat = _i16_be(accel, CAN_ACC_LSB_M_S2)
        gyr_b, gyr_sat = _i16_be(gyro, CAN_GYR_LSB_RAD_S)
        tmp_b, _ = _i16_be(temp[:, None], CAN_TEMP_LSB_C)
        for axis in range(3):
            status[acc_sat[:, axis]] |= np.uint32(CLIP_ACC_BITS[axis] | STATUS_CLIPPING_DETECTED)
            status[gyr_sat[:, axis]] |= np.uint32(CLIP_GYR_BITS[axis] | STATUS_CLIPPING_DETECTED)
        stf = (ticks * self.sample_time_scale + self.sample_time_offset_ticks) & 0xFFFFFFFF
        with self._lock:
            stalled = self._stall_until is not None and self.clock.now() < self._stall_until
            drop = set(self._drop)
            drop_frames = {i: set(v) for i, v in self._drop_frames.items()}
        out = []
        for j, k in enumerate(range(k0, k1)):
            counter = k & 0xFFFF
            if stalled or k in drop:
                if not stalled:
                    self.dropped_counters.append(counter)
                continue
            t = float(ticks[j]) / TICKS_PER_S
            group = ((CAN_SAMPLE_TIME, struct.pack(">I", int(stf[j]))),
                     (CAN_GROUP_COUNTER, struct.pack(">H", counter)),
                     (CAN_STATUS_WORD, struct.pack(">I", int(status[j]))),
                     (CAN_RATE_OF_TURN, gyr_b[j].tobytes()),
                     (CAN_ACCELERATION, acc_b[j].tobytes()),
                     (CAN_TEMPERATURE, tmp_b[j].tobytes()))
            for can_id, data in group:
                if k in drop_frames.get(can_id, ()):
                    continue
                out.append(can.Message(arbitration_id=can_id, is_extended_id=False, data=data, timestamp=t))
            self.groups_sent += 1
        return out
