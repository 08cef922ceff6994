"""Xsens MTi CAN output via python-can (any interface) decoded with cantools from ``dbc/xsens_mti.dbc``.

protocols.md section 2: the CAN ID is the data identifier, values are big-endian int16 with power-of-two
scales. A sample is a *group* of frames: SampleTime (10 kHz ticks), GroupCounter, StatusWord, RateOfTurn,
Acceleration, Temperature (HR variants accepted). Data frames carry no time of their own, so a group is told
apart by arrival: it opens with SampleTime and/or GroupCounter (IDs 0x005/0x006, the lowest, so first on the bus
when the device queues a sample's frames together), takes the data frames that follow, and is complete as soon
as it holds every kind the previous complete group held (or when the next group opens). Data frames before any
SampleTime/GroupCounter (joining mid-group, a lost SampleTime frame) are dropped, never given a neighbour's time.
A group without SampleTime, Acceleration or RateOfTurn is not a sample; the GroupCounter gap it leaves is counted
in ``stats``.

The MTi's CAN output (rate, IDs) is configured over Xbus or MT Manager, not over CAN; ``configure(rate)``
therefore states the expected rate, and ``start`` checks the stream against it.

SampleTime's unit: the DBC and xspublic say microseconds, Xsens' own ROS CAN driver (and the firmware this
project was first run against) 100 us ticks. ``sample_time_unit="auto"`` tells them apart from the first two
samples: SampleTime ticks per GroupCounter step against the configured rate (10 000 / rate in 100 us ticks,
1 000 000 / rate in microseconds; within 5 %); a stream that fits neither is refused naming both readings.
Without a configured rate, a step under 500 ticks can only be 100 us ticks (a microsecond clock would mean more
than 2 kHz) and a longer one is taken as microseconds (an MTi below 20 Hz on CAN would be misread: give the
rate or the unit). ``"100us"`` or ``"us"`` states it (station option ``sample_time_unit``). The times are then
checked against the GroupCounter and the rate (:mod:`drivers.timebase`).
"""

from __future__ import annotations

import collections
import os
import queue

import can
import cantools

from drivers import xbus
from drivers.timebase import TimeBase
from drivers.base import (Deadline, WallClock, DeviceInfo, Disconnected, DriverError, DriverTimeout, ImuDriver, ImuSample,
                          ProtocolError, StreamStats)

DBC_PATH = os.path.join(os.path.dirname(__file__), "dbc", "xsens_mti.dbc")
SAMPLE_TIME, GROUP_COUNTER, STATUS_WORD = "SampleTime", "GroupCounter", "StatusWord"
ACCELERATION, RATE_OF_TURN, TEMPERATURE = "Acceleration", "RateOfTurn", "Temperature"
# message -> (kind in a group, signal names)
_MESSAGES = {
    SAMPLE_TIME: ("time", ("SampleTimeFine",)),
    GROUP_COUNTER: ("counter", ("GroupCounter",)),
    STATUS_WORD: ("status", None),
    ACCELERATION: ("accel", ("accX", "accY", "accZ")),
    "AccelerationHR": ("accel", ("accHrX", "accHrY", "accHrZ")),
    RATE_OF_TURN: ("gyro", ("gyrX", "gyrY", "gyrZ")),
    "RateOfTurnHR": ("gyro", ("gyrHrX", "gyrHrY", "gyrHrZ")),
    TEMPERATURE: ("temp", ("Temperature",)),
}
_REQUIRED = {"time", "accel", "gyro"}
SAMPLE_TIME_UNITS = {"100us": 10_000, "us": 1_000_000}  # SampleTime ticks per second
UNIT_MATCH_REL = 0.05  # a measured sample step within 5 % of the expected one identifies the unit
_ANCHORS = {"time", "counter"}
# StatusWord signals -> (first bit in the u32, width) (protocols.md 1.7)
STATUS_BITS = {
    "SelfTestOk": (0, 1), "OrientationValid": (1, 1), "GpsValid": (2, 1), "NoRotation": (3, 2),
    "RepresentativeMotion": (5, 1), "ExternalClockSynced": (6, 1),
    "ClipAccX": (8, 1), "ClipAccY": (9, 1), "ClipAccZ": (10, 1), "ClipGyrX": (11, 1), "ClipGyrY": (12, 1),
    "ClipGyrZ": (13, 1), "ClipMagX": (14, 1), "ClipMagY": (15, 1), "ClipMagZ": (16, 1),
    "Retransmitted": (18, 1), "ClippingDetected": (19, 1), "Interpolated": (20, 1), "SyncIn": (21, 1),
    "SyncOut": (22, 1), "FilterMode": (23, 3), "HaveGnssTimePulse": (26, 1), "RtkStatus": (27, 2),
}


def load_dbc(path: str = DBC_PATH):
    """The MTi CAN database (cantools)."""
    return cantools.database.load_file(path)


def status_word(signals: dict) -> int:
    """The u32 status word from the decoded StatusWord signals."""
    word = 0
    for name, (bit, width) in STATUS_BITS.items():
        word |= (int(signals.get(name, 0)) & ((1 << width) - 1)) << bit
    return word


class _QueueListener(can.Listener):
    """Frames (and a bus failure, as the exception) into a queue, from the Notifier's thread."""

    def __init__(self, q: queue.Queue):
        self.q = q

    def on_message_received(self, msg: can.Message) -> None:
        self.q.put(msg)

    def on_error(self, exc: Exception) -> None:
        self.q.put(exc)




class XsensCanImu(ImuDriver):
    """An Xsens MTi on CAN: ``interface``/``channel``/``bitrate`` as for ``can.Bus`` (socketcan, pcan, kvaser,
    slcan, virtual, ...), or an existing ``bus`` (left open on close). ``serial``: the DUT serial to report (CAN
    frames carry no device identity). ``id_base``: added to every DBC ID, for a device configured with other
    IDs. ``bus_kwargs``: passed to ``can.Bus`` (e.g. ``sleep_after_open`` for slcan). ``sample_time_unit``:
    ``auto`` (detected, see the module docstring), ``100us`` or ``us``. ``time_tolerance_s``: how far a
    SampleTime step may differ from what the GroupCounter and the rate say (plus 2 % of the period).
    """

    def __init__(self, interface: str = "socketcan", channel: str = "can0", bitrate: int | None = None, bus=None,
                 clock=None, timeout_s: float = 1.0, *, serial: str = "", dbc_path: str = DBC_PATH,
                 id_base: int = 0, min_wall_timeout_s: float = 0.25, bus_kwargs: dict | None = None,
                 sample_time_unit: str = "auto", time_tolerance_s: float = 2e-4):
        if sample_time_unit not in ("auto", *SAMPLE_TIME_UNITS):
            raise ValueError(f"sample_time_unit must be auto, 100us or us, got {sample_time_unit!r}")
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self.clock = clock or WallClock()
        self.timeout_s = float(timeout_s)
        self.serial = serial
        self.min_wall_timeout_s = float(min_wall_timeout_s)
        self.bus_kwargs = dict(bus_kwargs or {})
        self.db = load_dbc(dbc_path)
        self._by_id = {}
        for name, (kind, signals) in _MESSAGES.items():
            msg = self.db.get_message_by_name(name)
            self._by_id[msg.frame_id + id_base] = (msg, kind, signals)
        self._given_bus = bus
        self._bus = None
        self._notifier = None
        self._frames: queue.Queue = queue.Queue()
        self.stats = StreamStats()
        self.rate_hz: float | None = None
        self.incomplete_groups = 0  # groups without SampleTime, Acceleration or RateOfTurn (not samples)
        self.unanchored_frames = 0  # data frames with no SampleTime/GroupCounter before them (dropped)
        self.sample_time_unit = sample_time_unit
        self.time_tolerance_s = float(time_tolerance_s)
        self.tick_hz: int | None = SAMPLE_TIME_UNITS.get(sample_time_unit)  # None until detected
        self._timebase: TimeBase | None = None
        self._streaming = False
        self._reset_stream()

    @property
    def where(self) -> str:
        return f"CAN {self.interface}:{self.channel}"

    # ------------------------------------------------------------------ bus
    def open(self) -> None:
        if self._bus is not None:
            return
        if self._given_bus is not None:
            self._bus = self._given_bus
        else:
            kwargs = dict(self.bus_kwargs)
            if self.bitrate is not None:
                kwargs["bitrate"] = self.bitrate
            try:
                self._bus = can.Bus(interface=self.interface, channel=self.channel, **kwargs)
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                raise Disconnected(f"{self.where}: cannot open the CAN bus ({exc}); is the adapter plugged in, "
                                   f"the interface up and the bitrate right?") from None
        self._frames = queue.Queue()
        self._notifier = can.Notifier(self._bus, [_QueueListener(self._frames)], timeout=0.05)

    def close(self) -> None:
        notifier, self._notifier = self._notifier, None
        if notifier is not None:
            notifier.stop(timeout=1.0)
        bus, self._bus = self._bus, None
        if bus is not None and bus is not self._given_bus:
            try:
                bus.shutdown()
            except (can.CanError, OSError):
                pass
        self._streaming = False

    def device_info(self) -> DeviceInfo:
        return DeviceInfo(serial=self.serial, model="Xsens MTi (CAN)", firmware="",
                          extra={"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate,
                                 "sample_time_unit": self.sample_time_unit})

    def configure(self, rate_hz: float) -> None:
        if not 0 < rate_hz <= 2000:
            raise ValueError(f"{self.where}: rate must be in (0, 2000] Hz, got {rate_hz}")
        self.rate_hz = float(rate_hz)

    def start(self) -> None:
        if self._bus is None:
            raise DriverError(f"{self.where}: the bus is not open (call open() first)")
        self._drain()
        self._reset_stream()
        self._streaming = True
        if self.rate_hz:  # unit and rate are checked before start() returns
            deadline = Deadline(self.clock, self.timeout_s, self.min_wall_timeout_s)
            while self._timebase is None or self._timebase.period_ticks is None:
                self._take_frame(deadline)

    def stop(self) -> None:
        self._streaming = False

    def _drain(self) -> None:
        while True:
            try:
                self._frames.get_nowait()
            except queue.Empty:
                return

    # ------------------------------------------------------------------ stream
    def _reset_stream(self) -> None:
        self._queue: collections.deque[ImuSample] = collections.deque()
        self._raw: collections.deque[tuple] = collections.deque()  # complete groups the time base has not seen
        self._group: dict = {}
        self._expected: set = set()
        if self._timebase is not None:
            self._timebase.restart()
            if self.rate_hz:
                self._timebase.set_rate(self.rate_hz)
        self.stats = StreamStats()

    def read(self, timeout_s: float | None = None) -> ImuSample:
        return self._deliver(self._next(timeout_s))

    def _next(self, timeout_s: float | None = None) -> ImuSample:
        if self._queue:
            return self._queue.popleft()
        if self._bus is None or not self._streaming:
            raise DriverError(f"{self.where}: not streaming (call open() and start() first)")
        deadline = Deadline(self.clock, self.timeout_s if timeout_s is None else timeout_s, self.min_wall_timeout_s)
        while not self._queue:
            if self._timebase is not None and self._timebase.error is not None:
                raise self._timebase.error
            self._take_frame(deadline)
        return self._queue.popleft()

    def _take_frame(self, deadline: Deadline) -> None:
        """One frame from the bus into the current group (and decided samples into the queue)."""
        try:
            msg = self._frames.get(timeout=0.02)
        except queue.Empty:
            if deadline.expired():
                raise DriverTimeout(f"{self.where}: no complete IMU sample within {deadline.timeout_s} s (expected "
                                    f"SampleTime, Acceleration and RateOfTurn frames): device silent, unpowered, "
                                    f"wrong bitrate or bus off?") from None
            return
        if isinstance(msg, BaseException):
            raise Disconnected(f"{self.where}: the bus failed ({msg})")
        self._on_frame(msg)
        self._decide()

    def _decide(self) -> None:
        """Complete groups through the time base (once the SampleTime unit is known)."""
        if self._timebase is None or self._timebase.period_ticks is None:
            if len(self._raw) < 2:
                return
            self._detect_unit(self._raw[0], self._raw[1])
        timebase, tick_hz = self._timebase, self.tick_hz
        while self._raw:
            stf, counter, *item = self._raw.popleft()
            for (accel, gyro, temp, status), ticks, c in timebase.push(stf, counter, item):
                self._queue.append(ImuSample(ticks / tick_hz, accel, gyro, temp, c, status))

    def _detect_unit(self, first: tuple, second: tuple) -> None:
        """SampleTime's unit and the stream's rate from two samples (see the module docstring)."""
        steps = ((second[1] - first[1]) & 0xFFFF) if first[1] is not None and second[1] is not None else 1
        ticks = ((second[0] - first[0]) & 0xFFFFFFFF) / max(steps, 1)
        readings = {unit: hz / ticks if ticks else float("inf") for unit, hz in SAMPLE_TIME_UNITS.items()}
        candidates = [self.sample_time_unit] if self.sample_time_unit != "auto" else list(SAMPLE_TIME_UNITS)
        if self.rate_hz:
            fits = [u for u in candidates if abs(readings[u] - self.rate_hz) <= UNIT_MATCH_REL * self.rate_hz]
            if not fits:
                shown = ", ".join(f"{readings[u]:g} Hz if SampleTime counts {u}" for u in candidates)
                first_unit = candidates[0]
                raise ProtocolError(f"{self.where}: the MTi streams at {readings[first_unit]:g} Hz, {self.rate_hz:g} Hz "
                                    f"expected ({shown}); set its CAN output rate over Xbus (SetCanOutputConfig) or "
                                    f"MT Manager, or state sample_time_unit")
            unit, rate = fits[0], self.rate_hz
        else:
            unit = candidates[0] if len(candidates) == 1 else ("100us" if ticks < 500 else "us")
            rate = readings[unit]
        how = "stated" if self.sample_time_unit != "auto" else "detected"
        self.sample_time_unit, self.tick_hz = unit, SAMPLE_TIME_UNITS[unit]
        self._event("imu_time_unit", unit=unit, rate_hz=rate, message=(
            f"{self.where}: SampleTime in {'microseconds' if unit == 'us' else '100 us ticks'} ({how}: {ticks:g} "
            f"per sample, {rate:g} Hz)"))
        self._timebase = TimeBase(self.tick_hz, time_modulus=1 << 32, counter_modulus=1 << 16,
                                  tolerance_ticks=self.time_tolerance_s * self.tick_hz, where=self.where,
                                  on_event=self._event)
        self._timebase.set_rate(rate)

    def _deliver(self, sample: ImuSample) -> ImuSample:
        """Count a sample as the caller gets it (gaps are counted as groups complete)."""
        self.stats.take_time_base(self._timebase.counts)
        self.stats.samples += 1
        if sample.status is not None and sample.status & xbus.STATUS_CLIPPING_MASK:
            self.stats.clipped_samples += 1
        return sample

    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        entry = self._by_id.get(msg.arbitration_id)
        if entry is None:
            return
        spec, kind, names = entry
        try:
            values = spec.decode(msg.data, decode_choices=False)
        except Exception:  # noqa: BLE001 - cantools raises several types for a short/odd frame
            self.stats.discarded_bytes += len(msg.data)
            return
        group = self._group
        if kind in _ANCHORS:
            # SampleTime / GroupCounter open a group: lowest IDs, so first on the bus when a sample's frames are
            # queued together (protocols.md 2: lower ID wins arbitration)
            if kind in group or not group.keys() <= _ANCHORS:
                self._finish()
        elif not group:
            self.unanchored_frames += 1  # joined mid-group, or this group's SampleTime was lost
            return
        elif kind in group:
            self._finish()  # the next group's SampleTime and GroupCounter were lost: this frame has no time
            self.unanchored_frames += 1
            return
        if names is None:
            value = status_word(values)
        elif len(names) == 1:
            value = values[names[0]]
        else:
            value = tuple(float(values[n]) for n in names)
        self._group[kind] = value
        if self._expected and self._expected <= self._group.keys():
            self._finish()

    def _finish(self) -> None:
        group, self._group = self._group, {}
        if not _REQUIRED <= group.keys():
            self.incomplete_groups += 1
            return
        self._expected = set(group)
        counter = group.get("counter")
        temp = group.get("temp")
        self._raw.append((int(group["time"]), None if counter is None else int(counter), group["accel"],
                          group["gyro"], None if temp is None else float(temp), group.get("status")))
