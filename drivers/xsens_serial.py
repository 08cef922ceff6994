"""Xsens MTi over a serial port (Xbus, MTData2), opened with ``serial.serial_for_url``.

A device path, a pty, ``socket://host:port``, ``loop://`` all work unchanged. Host sequence (protocols.md 1.2,
after ethz ``MTDevice`` and einride ``Client``): flush, GoToConfig (skipping MTData2 that is still streaming),
ReqDID / ReqProductCode / ReqFWRev, [SetBaudrate, Reset, reopen], SetOutputConfiguration, GoToMeasurement,
then MTData2.

Baud rate: with ``baudrate=None`` (the default) the driver finds the device's rate at open (the factory 115 200
first, then every Xbus rate from the fastest down; the first rate at which a valid frame comes back). At
``configure(rate)`` it needs ``rate x frame bytes x 10`` baud (8N1); when the port's rate cannot carry that, it
switches to the lowest Xbus rate that can (up to ``max_baudrate``): SetBaudrate, Reset, reopen the port at the
new rate, answer the device's WakeUp (or bring it back to Config), and confirm with ReqBaudrate. A device that
does not answer at the new rate is looked for at the old one: found there, the driver says so (an
``imu_baudrate_fallback`` event, and the error that the rate cannot be carried); found at neither, DriverTimeout.
The MTi stores the new rate (it answers there after a power cycle too): the next open finds it.

Sample time is SampleTimeFine (10 kHz ticks) unwrapped past 2^32, checked against the PacketCounter and the
configured rate (:mod:`drivers.timebase`: a time that disagrees is repaired from the counter, or the sample
dropped, counted in ``stats`` and reported as a driver event; too many abort with TimeBaseError); PacketCounter
gaps are counted in ``stats``; the status word (clipping flags) is kept on every sample. Every wait is bounded: timeouts are
measured on ``clock`` (virtual seconds in a simulated run) but never shorter than ``min_wall_timeout_s`` of
wall time, so the host's own latency under a fast virtual clock does not pass for a silent device.
"""

from __future__ import annotations

import collections
import time

import numpy as np
import serial

from drivers import xbus
from drivers.base import (Deadline, DeviceError, DeviceInfo, Disconnected, DriverError, DriverTimeout, ImuDriver,
                          ImuSample, ProtocolError, SampleBatch, StreamStats, WallClock)
from drivers.serial_port import SerialPortDriver
from drivers.timebase import TimeBase
from drivers.xbus_stream import Mtdata2Samples, XbusStreamParser
from drivers.xbus import Mid, Xdi

PRECISIONS = {"f32": xbus.Precision.F32, "fp1220": xbus.Precision.FP1220, "fp1632": xbus.Precision.FP1632,
              "f64": xbus.Precision.F64}
MAX_RATE_HZ = 2000  # MTi-600 series IMU data (SampleTimeFine resolution is 10 kHz)
UART_BITS_PER_BYTE = 10  # 8N1
# Xbus baud rates (protocols.md 1.3) in the order they are tried when looking for the device: the factory
# default first, then from the fastest down
STANDARD_BAUDRATES = sorted(xbus.BAUD_RATE_TO_CODE)
PROBE_ORDER = [115200] + [b for b in reversed(STANDARD_BAUDRATES) if b != 115200]
# read_batch sleeps until about this much of the stream (s of samples, and at most this many bytes: what a
# tty buffers without loss or stalling a pty's writer) can have arrived, then reads it all at once
READ_BATCH_S = 0.1
READ_BATCH_BYTES = 8192
RESET_WAKEUP_WAIT_S = 0.6  # after a Reset the MTi sends WakeUp and waits 0.5 s for the WakeUpAck
# A reply may queue behind streamed data still in the buffers; while frames keep coming the wait for it is
# restarted, up to this many times the timeout in all.
BACKLOG_WAIT_LIMIT = 20.0


class PortBusy(DriverError):
    """Another program holds the port (exclusive open failed)."""




class XsensSerialImu(SerialPortDriver, ImuDriver):
    """An Xsens MTi on ``port`` at ``baudrate`` (8N1; None: found at open, see the module docstring).

    ``timeout_s``: bound of every wait for the device (s on ``clock``); ``precision``: number format asked for
    accelerations, rates and temperature (``f32``, ``fp1220``, ``fp1632``, ``f64``); ``config_attempts``:
    GoToConfig is sent this many times before giving up (each waits ``timeout_s``); ``idle_flush_wall_s``: while
    waiting for a reply, after this much wall time without a byte a pending partial frame is given up (so
    garbage claiming a long frame cannot hold back a reply on a quiet line); ``time_tolerance_ticks``: how far
    (100 us ticks, plus 2 % of the period) a SampleTimeFine step may differ from what the PacketCounter and the
    rate say before the sample's time is not trusted (:mod:`drivers.timebase`); ``switch_baudrate``: whether
    ``configure`` may change the device's baud rate; ``max_baudrate``: the fastest rate it may choose (the host
    adapter's limit); ``reopen_timeout_s``: how long the port may be gone after a Reset (a USB device
    re-enumerates), s of wall time.
    """

    def __init__(self, port: str, baudrate: int | None = None, clock=None, timeout_s: float = 1.0, *,
                 precision: str = "f32", config_attempts: int = 3, min_wall_timeout_s: float = 0.25,
                 idle_flush_wall_s: float = 0.1, time_tolerance_ticks: float = 2.0, switch_baudrate: bool = True,
                 max_baudrate: int = 2_000_000, reopen_timeout_s: float = 5.0):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        if baudrate is not None and int(baudrate) <= 0:
            raise ValueError(f"baudrate must be > 0 (or None: found at open), got {baudrate!r}")
        self.port = port
        self.given_baudrate = None if baudrate is None else int(baudrate)
        self.baudrate = self.given_baudrate or 115200  # the port's current rate
        self.switch_baudrate = bool(switch_baudrate)
        self.max_baudrate = int(max_baudrate)
        self.reopen_timeout_s = float(reopen_timeout_s)
        self.clock = clock or WallClock()
        self.timeout_s = float(timeout_s)
        self.precision = PRECISIONS[precision]
        self.config_attempts = int(config_attempts)
        self.min_wall_timeout_s = float(min_wall_timeout_s)
        self.idle_flush_wall_s = float(idle_flush_wall_s)
        self._last_rx_wall = 0.0
        self.stats = StreamStats()
        self.rate_hz: float | None = None
        self._ser = None
        self._info: DeviceInfo | None = None
        self._timebase = TimeBase(xbus.SAMPLE_TIME_FINE_HZ, time_modulus=1 << 32, counter_modulus=1 << 16,
                                  tolerance_ticks=time_tolerance_ticks, where=port, on_event=self._event)
        self._after_reply: list[xbus.Message] = []
        self._last_sent, self._last_sent_mid, self._echoes = b"", -1, 0
        self._reset_stream()

    # ------------------------------------------------------------------ port
    def _open_port(self, baudrate: int):
        try:
            return serial.serial_for_url(self.port, baudrate=baudrate, timeout=0.02, write_timeout=1.0,
                                         exclusive=True)
        except serial.SerialException as exc:
            text = str(exc)
            if "exclusively lock" in text or "Resource temporarily unavailable" in text:
                raise PortBusy(f"{self.port}: port is in use by another program ({text})") from None
            raise Disconnected(f"{self.port}: cannot open the port ({text}); is the IMU plugged in and is this "
                               f"the right port?") from None
        except (ValueError, OSError) as exc:
            raise Disconnected(f"{self.port}: cannot open the port ({exc})") from None

    def open(self) -> None:
        if self._ser is not None:
            return
        self.baudrate = self.given_baudrate or 115200
        self._ser = self._open_port(self.baudrate)
        self._parser = XbusStreamParser(bids={xbus.BID_MASTER}, check_mtdata2=True)
        self._info = None
        self._bytes_in = 0
        self._echoes = 0  # our own frames read back (a loopback)
        self._reset_stream()
        self._timebase.reset()
        try:
            self._ser.reset_input_buffer()
            if self.given_baudrate is None:
                self._find_baudrate()
            self._go_to_config()
        except BaseException:
            self.close()
            raise

    def _set_port_baudrate(self, baudrate: int) -> None:
        """The port's rate (the device's is unchanged); what came at the old rate is dropped."""
        try:
            self._ser.baudrate = baudrate
            self._ser.reset_input_buffer()
        except (serial.SerialException, ValueError, OSError) as exc:
            raise Disconnected(f"{self.port}: cannot set the port to {baudrate} baud ({exc})") from None
        self._parser.reset()
        self.baudrate = baudrate

    def _find_baudrate(self) -> None:
        """The rate at which the device answers (module docstring); DriverTimeout naming the rates tried. The
        factory rate gets the full wait, the others a quarter of it each."""
        tried = []
        for rate in [b for b in PROBE_ORDER if b <= max(self.max_baudrate, 115200)]:
            self._set_port_baudrate(rate)
            tried.append(rate)
            share = 1.0 if len(tried) == 1 else 0.25
            deadline = Deadline(self.clock, share * self.timeout_s, share * self.min_wall_timeout_s)
            self._write(xbus.go_to_config())
            while not deadline.expired():
                msgs = self._read_messages(idle_flush=True)
                echoes = sum(1 for m in msgs if m.mid == self._last_sent_mid and m.to_bytes() == self._last_sent)
                self._echoes += echoes
                if len(msgs) > echoes:
                    if rate != 115200:
                        self._event("imu_baudrate_found", baudrate=rate,
                                    message=f"{self.port}: the IMU answers at {rate} baud")
                    self._after_reply = []
                    return
                if echoes:  # our own frame came back: a loopback, at any rate
                    break
            if self._echoes:
                break
        self._set_port_baudrate(PROBE_ORDER[0])
        raise DriverTimeout(f"{self.port}: no Xbus frame at any baud rate tried ({', '.join(map(str, tried))}; "
                            f"{self._wire_summary()}): {self._silence_hint()}")

    def _reopen(self, baudrate: int) -> None:
        """Close the port and open it again at ``baudrate``; after a Reset a USB device may be gone for a while
        (it re-enumerates), so the open is retried for up to ``reopen_timeout_s`` of wall time."""
        ser, self._ser = self._ser, None
        try:
            ser.close()
        except (serial.SerialException, OSError):
            pass
        end = time.monotonic() + self.reopen_timeout_s
        while True:
            try:
                self._ser = self._open_port(baudrate)
                break
            except Disconnected:
                if time.monotonic() > end:
                    raise
                time.sleep(0.05)
        self._parser.reset()
        self.baudrate = baudrate

    def _wake_to_config(self) -> bool:
        """After a Reset: answer the device's WakeUp (it then stays in Config), or bring it to Config if the
        WakeUp was missed (it then streams its stored configuration). False when nothing answers."""
        wake = Deadline(self.clock, RESET_WAKEUP_WAIT_S, min(self.min_wall_timeout_s, RESET_WAKEUP_WAIT_S))
        if self._await(Mid.WAKEUP, "Reset (WakeUp)", wake) is not None:
            self._write(xbus.wakeup_ack())
        try:
            self._go_to_config()
        except DriverTimeout:
            return False
        return True

    def _switch_baudrate(self, target: int, why: str) -> None:
        """SetBaudrate, Reset, reopen at ``target``, confirm; at the old rate again if the device is not at the
        new one (module docstring)."""
        old = self.baudrate
        self._request(xbus.set_baudrate(target), Mid.SET_BAUDRATE_ACK, f"SetBaudrate({target})")
        self._write(xbus.reset())
        self._await(Mid.RESET_ACK, "Reset", self._deadline(min(self.timeout_s, RESET_WAKEUP_WAIT_S)))
        self._reopen(target)
        if self._wake_to_config():
            code = self._request(xbus.req_baudrate(), Mid.SET_BAUDRATE_ACK, "ReqBaudrate").data
            reported = xbus.BAUD_CODE_TO_RATE.get(code[0]) if code else None
            if reported != target:
                raise ProtocolError(f"{self.port}: the IMU answers at {target} baud but reports "
                                    f"{reported or code.hex()} as its rate")
            self._info = None if self._info is None else DeviceInfo(
                self._info.serial, self._info.model, self._info.firmware, {**self._info.extra, "baudrate": target})
            self._event("imu_baudrate", baudrate=target, previous_baudrate=old,
                        message=f"{self.port}: baud rate switched from {old} to {target} for {why}")
            return
        self._reopen(old)
        if self._wake_to_config():
            text = (f"{self.port}: asked the IMU to switch to {target} baud for {why}; it did not answer at {target}"
                    f" and still answers at {old} baud (firmware without that rate, or an adapter that cannot run "
                    f"it)")
            self._event("imu_baudrate_fallback", level="warning", baudrate=old, wanted_baudrate=target,
                        message=text)
            raise DriverError(text)
        raise DriverTimeout(f"{self.port}: after SetBaudrate({target}) and Reset the IMU answers neither at {target} "
                            f"nor at {old} baud ({self._wire_summary()}); power-cycle it (it keeps its baud rate)")

    def _write(self, frame: bytes) -> None:
        ser = self._require_open()
        self._last_sent, self._last_sent_mid = frame, frame[2]
        try:
            ser.write(frame)
        except (serial.SerialException, OSError) as exc:
            raise Disconnected(f"{self.port}: write failed ({exc}); the IMU or its adapter went away") from None

    def _read_messages(self, idle_flush: bool = False) -> list[xbus.Message]:
        ser = self._require_open()
        try:
            chunk = ser.read(ser.in_waiting or 1)
        except (serial.SerialException, OSError) as exc:
            raise Disconnected(f"{self.port}: read failed ({exc}); the IMU or its adapter went away") from None
        now = time.monotonic()
        if not chunk:
            # waiting for a reply on an idle line: a pending candidate is not a frame in transit (it would keep
            # arriving). Not while streaming: there the next bytes complete it, and a busy host can be late.
            if idle_flush and self._parser.pending and now - self._last_rx_wall >= self.idle_flush_wall_s:
                return self._parser.flush()
            return []
        self._last_rx_wall = now
        self._bytes_in += len(chunk)
        return self._parser.feed(chunk)

    def _deadline(self, timeout_s: float | None = None) -> Deadline:
        return Deadline(self.clock, self.timeout_s if timeout_s is None else timeout_s, self.min_wall_timeout_s,
                         BACKLOG_WAIT_LIMIT)

    def _wire_summary(self) -> str:
        p = self._parser
        return (f"{self._bytes_in} bytes received, {p.frames} valid frames, {p.checksum_errors} checksum errors, "
                f"{p.discarded_bytes} bytes discarded")

    def _silence_hint(self) -> str:
        if self._echoes and self._echoes == self._parser.frames:
            return ("the port only echoes what is sent (loop://, a loopback plug, or an adapter's echo): no device "
                    "answers")
        if self._bytes_in == 0:
            return "no bytes at all: no device on this port, powered off, a wrong port or a wrong baud rate"
        if self._parser.discarded_bytes > 0.5 * self._bytes_in:  # a frame or two may pass by chance in garbage
            return (f"mostly bytes that are no Xbus frames ({self._parser.frames} valid frames): wrong baud rate "
                    f"(this port is at {self.baudrate})?")
        return "the device stopped answering"

    # ------------------------------------------------------------------ request / reply
    def _await(self, expect_mid: int, what: str, deadline: Deadline) -> xbus.Message | None:
        """The first message with ``expect_mid``; MTData2 and other messages in between are skipped. Streamed
        data still arriving (a backlog ahead of the reply) restarts the wait, within the deadline's limit."""
        while not deadline.expired():
            msgs = self._read_messages(idle_flush=True)
            echoes = sum(1 for m in msgs if m.mid == self._last_sent_mid and m.to_bytes() == self._last_sent)
            self._echoes += echoes
            if len(msgs) > echoes:
                deadline.restart()
            for k, msg in enumerate(msgs):
                if msg.mid == expect_mid:
                    self._after_reply = msgs[k + 1 :]  # arrived with the reply: the stream, after GoToMeasurement
                    return msg
                if msg.mid == Mid.ERROR:
                    code = msg.data[0] if msg.data else -1
                    raise DeviceError(f"{self.port}: the IMU answered {what} with Error "
                                      f"{xbus.error_code_name(code)}")
        return None

    def _request(self, frame: bytes, expect_mid: int, what: str) -> xbus.Message:
        self._write(frame)
        msg = self._await(expect_mid, what, self._deadline())
        if msg is None:
            raise DriverTimeout(f"{self.port}: no reply to {what} within {self.timeout_s} s (expected MID "
                                f"0x{expect_mid:02X}; {self._wire_summary()}): {self._silence_hint()}")
        return msg

    def _go_to_config(self) -> None:
        for _ in range(max(1, self.config_attempts)):
            self._write(xbus.go_to_config())
            if self._await(Mid.GOTO_CONFIG_ACK, "GoToConfig", self._deadline()) is not None:
                self._after_reply = []
                return
        raise DriverTimeout(f"{self.port}: no GoToConfig acknowledgement after {self.config_attempts} attempts of "
                            f"{self.timeout_s} s ({self._wire_summary()}): {self._silence_hint()}")

    # ------------------------------------------------------------------ ImuDriver
    def device_info(self) -> DeviceInfo:
        if self._info is None:
            did = xbus.decode_device_id(self._request(xbus.req_device_id(), Mid.DEVICE_ID, "ReqDID").data)
            code = xbus.decode_product_code(
                self._request(xbus.req_product_code(), Mid.PRODUCT_CODE, "ReqProductCode").data)
            fw = xbus.decode_firmware(self._request(xbus.req_firmware_rev(), Mid.FIRMWARE_REV, "ReqFWRev").data)
            self._info = DeviceInfo(serial=f"{did:08X}", model=code, firmware=fw,
                                    extra={"device_id": did, "port": self.port, "baudrate": self.baudrate})
        return self._info

    def output_items(self, rate_hz: int) -> list[tuple[int, int]]:
        """The SetOutputConfiguration items asked for ``rate_hz`` (protocols.md 1.4)."""
        p = int(self.precision)
        return [(Xdi.PACKET_COUNTER, xbus.OUTPUT_FREQ_MAX), (Xdi.SAMPLE_TIME_FINE, xbus.OUTPUT_FREQ_MAX),
                (Xdi.ACCELERATION | p, rate_hz), (Xdi.RATE_OF_TURN | p, rate_hz), (Xdi.TEMPERATURE | p, rate_hz),
                (Xdi.STATUS_WORD, xbus.OUTPUT_FREQ_MAX)]

    def frame_bytes(self) -> int:
        """Bytes of one MTData2 frame of this configuration on the wire."""
        width = xbus.PRECISION_BYTES[self.precision]
        payload = (3 + 2) + (3 + 4) + 2 * (3 + 3 * width) + (3 + width) + (3 + 4)
        return (4 if payload <= xbus.MAX_STANDARD_LENGTH else 6) + payload + 1

    def needed_baudrate(self, rate_hz: int) -> int:
        """Baud (8N1) that ``rate_hz`` frames of this configuration need."""
        return rate_hz * self.frame_bytes() * UART_BITS_PER_BYTE

    def configure(self, rate_hz: float) -> None:
        rate = int(round(rate_hz))
        if abs(rate - rate_hz) > 1e-9 or not 1 <= rate <= MAX_RATE_HZ:
            raise ValueError(f"{self.port}: output rate must be a whole number of Hz in 1..{MAX_RATE_HZ}, "
                             f"got {rate_hz}")
        needed = self.needed_baudrate(rate)
        if needed > self.baudrate:
            what = f"{rate} Hz of {self.frame_bytes()}-byte frames needs {needed} baud, the port runs at {self.baudrate}"
            carrying = [b for b in STANDARD_BAUDRATES if needed <= b <= self.max_baudrate]
            if not self.switch_baudrate:
                raise DriverError(f"{self.port}: {what}; choose a higher baud rate or a lower rate (or let the driver "
                                  f"switch: switch_baudrate)")
            if not carrying:
                raise DriverError(f"{self.port}: {what}, and no Xbus baud rate up to max_baudrate ({self.max_baudrate})"
                                  f" carries it; choose a lower rate")
            self._require_open()
            self._switch_baudrate(carrying[0], f"{rate} Hz ({needed} baud needed)")
        items = self.output_items(rate)
        ack = self._request(xbus.set_output_configuration(items), Mid.OUTPUT_CONFIGURATION,
                            "SetOutputConfiguration")
        applied = dict(xbus.decode_output_configuration(ack.data))
        for xdi, freq in items:
            if xdi not in applied:
                raise DeviceError(f"{self.port}: the IMU left 0x{xdi:04X} out of its output configuration "
                                  f"(applied {[(hex(x), f) for x, f in applied.items()]})")
            if freq != xbus.OUTPUT_FREQ_MAX and applied[xdi] != freq:
                raise DeviceError(f"{self.port}: asked {freq} Hz for 0x{xdi:04X}, the IMU applied {applied[xdi]} Hz")
        self.rate_hz = float(rate)

    def _stored_rate(self) -> float:
        """The output rate of the device's current configuration (for a start() without configure())."""
        ack = self._request(xbus.req_output_configuration(), Mid.OUTPUT_CONFIGURATION, "ReqOutputConfiguration")
        rates = [f for _, f in xbus.decode_output_configuration(ack.data) if f not in (0, xbus.OUTPUT_FREQ_MAX)]
        return float(max(rates)) if rates else float(MAX_RATE_HZ)

    def start(self) -> None:
        self._reset_stream()
        rate = self.rate_hz or self._stored_rate()
        self._timebase.set_rate(rate)
        self._batch_bytes = max(self.frame_bytes(), min(READ_BATCH_BYTES, int(rate * self.frame_bytes() * READ_BATCH_S)))
        self._wall_bytes_per_s = rate * self.frame_bytes() * float(getattr(self.clock, "speed", 1.0))
        self._request(xbus.go_to_measurement(), Mid.GOTO_MEASUREMENT_ACK, "GoToMeasurement")
        after, self._after_reply = self._after_reply, []
        self._batches += self._stream.items(after)  # the first samples may come with the acknowledgement

    def stop(self) -> None:
        if self._ser is not None:
            self._go_to_config()
        if self._stream is not None:
            self._batches += self._stream.flush()

    def read(self, timeout_s: float | None = None) -> ImuSample:
        ready = self._ready
        if not ready:
            if not self._batches:
                self._wait_for_samples(timeout_s, want_bytes=0)
            ready.extend(SampleBatch.concat(self._batches).samples())
            self._batches.clear()
        sample = ready.popleft()
        self.stats.samples += 1
        if sample.status is not None and sample.status & xbus.STATUS_CLIPPING_MASK:
            self.stats.clipped_samples += 1
        return sample

    def read_batch(self, timeout_s: float | None = None) -> SampleBatch:
        """Every sample decoded so far, at least one: waits for the first up to ``timeout_s``, reading about
        READ_BATCH_S of the stream at a time (fewer, larger reads: the CPU a 2 kHz stream costs)."""
        if not self._ready and not self._batches:
            self._wait_for_samples(timeout_s, want_bytes=self._batch_bytes)
        parts = [SampleBatch.of(self._ready)] if self._ready else []
        self._ready.clear()
        parts += self._batches
        self._batches.clear()
        batch = SampleBatch.concat(parts)
        status = batch.status
        self.stats.samples += len(batch)
        self.stats.clipped_samples += int(np.count_nonzero((status > 0) & (status & xbus.STATUS_CLIPPING_MASK != 0)))
        return batch

    # ------------------------------------------------------------------ stream
    @property
    def format_errors(self) -> int:
        """Checksum-valid MTData2 frames whose packets did not decode."""
        return self._stream.format_errors if self._stream is not None else 0

    def _wait_for_samples(self, timeout_s: float | None, want_bytes: int) -> None:
        """Read the port until the stream has decided at least one sample. With ``want_bytes``, first sleep
        until about that many bytes can have arrived (at most READ_BATCH_S): one wake-up per batch, not one per
        burst the device sends."""
        ser = self._require_open()
        deadline = self._deadline(timeout_s)
        while not self._batches:
            error = self._stream.error or self._timebase.error
            if error is not None:
                raise error
            if want_bytes:
                try:
                    missing = want_bytes - ser.in_waiting
                except (serial.SerialException, OSError) as exc:
                    raise Disconnected(f"{self.port}: read failed ({exc}); the IMU or its adapter went away") from None
                if missing > 0:
                    time.sleep(min(READ_BATCH_S, missing / self._wall_bytes_per_s))
            if not self._read_stream(drain=bool(want_bytes)) and deadline.expired():
                rate = f"{self.rate_hz:g} Hz" if self.rate_hz else "the configured rate"
                raise DriverTimeout(f"{self.port}: no IMU sample within {timeout_s or self.timeout_s} s (expected "
                                    f"MTData2 at {rate}; {self._wire_summary()}): {self._silence_hint()}")

    def _read_stream(self, drain: bool = False) -> bool:
        """One read of the port (what is there, else up to the port's 20 ms for a first byte) into the stream;
        with ``drain``, then everything the port holds (a tty hands out at most 4 KiB per read). False when
        nothing came."""
        ser = self._ser
        try:
            chunk = ser.read(ser.in_waiting or 1)
            while drain and chunk and len(chunk) < 4 * READ_BATCH_BYTES:
                waiting = ser.in_waiting
                if not waiting:
                    break
                chunk += ser.read(waiting)
        except (serial.SerialException, OSError) as exc:
            raise Disconnected(f"{self.port}: read failed ({exc}); the IMU or its adapter went away") from None
        if not chunk:
            return False
        self._last_rx_wall = time.monotonic()
        self._bytes_in += len(chunk)
        self._batches += self._stream.feed(chunk)
        self.stats.checksum_errors = self._parser.checksum_errors - self._base_checksum_errors
        self.stats.discarded_bytes = self._parser.discarded_bytes - self._base_discarded
        self.stats.take_time_base(self._timebase.counts)
        return True

    def _reset_stream(self) -> None:
        self._batches: list[SampleBatch] = []  # decided, not yet read
        self._ready: collections.deque[ImuSample] = collections.deque()  # read() takes these one by one
        self._timebase.restart()
        parser = getattr(self, "_parser", None)
        self._stream = Mtdata2Samples(parser, self._timebase, self.port) if parser is not None else None
        self.stats = StreamStats()
        self._base_checksum_errors = parser.checksum_errors if parser else 0
        self._base_discarded = parser.discarded_bytes if parser else 0
        if not hasattr(self, "_bytes_in"):
            self._bytes_in = 0
