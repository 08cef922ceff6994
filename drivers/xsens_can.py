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
"""

from __future__ import annotations

import collections
import os
import queue

import can
import cantools

from drivers import xbus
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
    IDs. ``bus_kwargs``: passed to ``can.Bus`` (e.g. ``sleep_after_open`` for slcan).
    """

    def __init__(self, interface: str = "socketcan", channel: str = "can0", bitrate: int | None = None, bus=None,
                 clock=None, timeout_s: float = 1.0, *, serial: str = "", dbc_path: str = DBC_PATH,
                 id_base: int = 0, min_wall_timeout_s: float = 0.25, bus_kwargs: dict | None = None):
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
                          extra={"interface": self.interface, "channel": self.channel, "bitrate": self.bitrate})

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
        if self.rate_hz:
            first, second = self._next(), self._next()
            self._queue.extendleft((second, first))
            period = round(1e4 / self.rate_hz)
            got = round((second.t - first.t) * 1e4 / max(1, ((second.counter or 0) - (first.counter or 0)) & 0xFFFF))
            if abs(got - period) > 1:
                rate = 1e4 / got if got else float("inf")
                raise ProtocolError(f"{self.where}: the MTi streams at {rate:g} Hz, {self.rate_hz:g} Hz expected; "
                                    f"set its CAN output rate over Xbus (SetCanOutputConfig) or MT Manager")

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
        self._group: dict = {}
        self._expected: set = set()
        self._timeline = xbus.SampleTimeline()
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
            try:
                msg = self._frames.get(timeout=0.02)
            except queue.Empty:
                if deadline.expired():
                    raise DriverTimeout(f"{self.where}: no complete IMU sample within "
                                        f"{timeout_s or self.timeout_s} s (expected SampleTime, Acceleration and "
                                        f"RateOfTurn frames): device silent, unpowered, wrong bitrate or "
                                        f"bus off?") from None
                continue
            if isinstance(msg, BaseException):
                raise Disconnected(f"{self.where}: the bus failed ({msg})")
            self._on_frame(msg)
        return self._queue.popleft()

    def _deliver(self, sample: ImuSample) -> ImuSample:
        """Count a sample as the caller gets it (gaps are counted as groups complete)."""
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
        stf = int(group["time"])
        t = self._timeline.time_s(stf)
        counter = group.get("counter")
        if counter is not None:
            counter = int(counter)
        self._timeline.count(counter, self.stats)
        status = group.get("status")
        temp = group.get("temp")
        self._queue.append(ImuSample(t, group["accel"], group["gyro"],
                                     None if temp is None else float(temp), counter, status))
