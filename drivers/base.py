"""Interfaces every device family implements, the sample type and the driver errors.

``benchctl`` reaches hardware only through this module. An interface is small on purpose (as python-can's
``BusABC``): one module per device family implements it, and the emulated devices in ``sim/`` speak the real
bytes so that tests run the real drivers.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import numpy as np

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------- clock
class WallClock:
    """Wall-clock time (monotonic, s): the default clock of drivers and emulators. Anything with ``now()`` and
    ``sleep(seconds)`` can replace it (``benchctl.clock.VirtualClock`` in simulated runs)."""

    speed = 1.0

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class Deadline:
    """Expires when ``timeout_s`` passed on ``clock`` *and* at least ``min_wall_s`` of wall time.

    ``restart()`` starts the wait again (the device is visibly alive), but never past ``restarts_limit`` times
    the first wait, so that a device that streams and never answers still fails in bounded time."""

    def __init__(self, clock, timeout_s: float, min_wall_s: float, restarts_limit: float = 1.0):
        self._clock, self._timeout_s, self._min_wall_s = clock, timeout_s, min_wall_s
        self._end = clock.now() + timeout_s
        self._wall_end = time.monotonic() + min_wall_s
        self._hard_end = clock.now() + restarts_limit * timeout_s
        self._hard_wall_end = time.monotonic() + restarts_limit * min_wall_s

    @property
    def timeout_s(self) -> float:
        return self._timeout_s

    def restart(self) -> None:
        self._end = min(self._clock.now() + self._timeout_s, self._hard_end)
        self._wall_end = min(time.monotonic() + self._min_wall_s, self._hard_wall_end)

    def expired(self) -> bool:
        return self._clock.now() >= self._end and time.monotonic() >= self._wall_end


# ----------------------------------------------------------------------------------------------- errors
class DriverError(Exception):
    """Base of every driver error. The message says which port, what was expected and what came."""


class DriverTimeout(DriverError):
    """The device did not answer (or stopped streaming) within the bounded time."""


class ProtocolError(DriverError):
    """Bytes arrived that do not follow the protocol (bad frame, unexpected reply)."""


class Disconnected(DriverError):
    """The port or bus went away (cable pulled, device reset, adapter removed)."""


class DeviceError(DriverError):
    """The device reported an error of its own (Xbus Error message, drive axis error)."""


class TableFault(DeviceError):
    """The turntable drive is in a fault state, or its heartbeat was lost."""


# ----------------------------------------------------------------------------------------------- IMU
@dataclass(frozen=True, slots=True)
class ImuSample:
    """One raw IMU sample, in the IMU's own nominal units.

    t: s, from the IMU's own sample clock (unwrapped, monotonic). accel: raw f' (m/s^2). gyro: raw w' (rad/s).
    temperature: deg C or None. counter: the device's packet counter or None. status: device status word
    (clipping flags etc.) or None.
    """

    t: float
    accel: tuple[float, float, float]
    gyro: tuple[float, float, float]
    temperature: float | None = None
    counter: int | None = None
    status: int | None = None


SAMPLE_FIELDS = ("t", "accel", "gyro", "temperature", "counter", "status")
# one record per sample, where samples must travel as one array (held by the time base check)
SAMPLE_DTYPE = np.dtype([("t", "f8"), ("accel", "f8", (3,)), ("gyro", "f8", (3,)), ("temperature", "f8"),
                         ("counter", "i8"), ("status", "i8")])


class SampleBatch:
    """Many samples as arrays, fields as :class:`ImuSample`'s: ``t`` (n,) s, ``accel`` (n, 3) m/s^2, ``gyro``
    (n, 3) rad/s, ``temperature`` (n,) deg C (NaN: none), ``counter`` and ``status`` (n,) int64 (-1: none)."""

    __slots__ = SAMPLE_FIELDS

    def __init__(self, t, accel, gyro, temperature, counter, status):
        self.t, self.accel, self.gyro = t, accel, gyro
        self.temperature, self.counter, self.status = temperature, counter, status

    def __len__(self) -> int:
        return len(self.t)

    def samples(self) -> list[ImuSample]:
        """The same samples as :class:`ImuSample` objects."""
        return [ImuSample(t, tuple(a), tuple(g), None if temp != temp else temp, None if c < 0 else c,
                          None if st < 0 else st)
                for t, a, g, temp, c, st in zip(self.t.tolist(), self.accel.tolist(), self.gyro.tolist(),
                                                self.temperature.tolist(), self.counter.tolist(),
                                                self.status.tolist())]

    def select(self, index) -> "SampleBatch":
        """The samples at ``index`` (a mask, indices or a slice)."""
        return SampleBatch(*(getattr(self, f)[index] for f in SAMPLE_FIELDS))

    @classmethod
    def of(cls, samples: Iterable[ImuSample]) -> "SampleBatch":
        samples = list(samples)
        return cls(np.array([s.t for s in samples], float), np.array([s.accel for s in samples], float).reshape(-1, 3),
                   np.array([s.gyro for s in samples], float).reshape(-1, 3),
                   np.array([np.nan if s.temperature is None else s.temperature for s in samples], float),
                   np.array([-1 if s.counter is None else s.counter for s in samples], np.int64),
                   np.array([-1 if s.status is None else s.status for s in samples], np.int64))

    @classmethod
    def of_records(cls, records: np.ndarray) -> "SampleBatch":
        """From a ``SAMPLE_DTYPE`` array."""
        return cls(*(records[f] for f in SAMPLE_FIELDS))

    @classmethod
    def concat(cls, batches: list["SampleBatch"]) -> "SampleBatch":
        if len(batches) == 1:
            return batches[0]
        if not batches:
            return cls.of([])
        return cls(*(np.concatenate([getattr(b, f) for b in batches]) for f in SAMPLE_FIELDS))


@dataclass(frozen=True)
class DeviceInfo:
    """Identity of a connected IMU: serial (the DUT serial in results), model and firmware strings."""

    serial: str
    model: str = ""
    firmware: str = ""
    extra: dict = field(default_factory=dict)


@dataclass
class StreamStats:
    """What a driver saw on the wire; reported to the technician after a recording."""

    samples: int = 0
    gaps: int = 0  # number of discontinuities in the packet counter
    lost_samples: int = 0  # samples missing according to the packet counter
    checksum_errors: int = 0
    discarded_bytes: int = 0
    clipped_samples: int = 0
    # the time base check (drivers.timebase): samples whose time disagreed with their counter and the rate
    time_repaired: int = 0  # time taken from the counter
    counter_repaired: int = 0  # counter taken from the time
    time_dropped: int = 0  # neither trusted: dropped (and counted in lost_samples)

    def take_time_base(self, counts) -> None:
        """Copy a :class:`drivers.timebase.TimeBaseCounts` into these stats."""
        self.gaps, self.lost_samples = counts.gaps, counts.lost
        self.time_repaired, self.counter_repaired = counts.repaired_time, counts.repaired_counter
        self.time_dropped = counts.dropped


class ImuDriver(ABC):
    """A raw IMU stream. Usable as a context manager (``close`` on exit, whatever happened).

    Besides samples a driver reports *events* worth a journal line (a sample whose time was repaired, a baud
    rate switched): :meth:`take_events` hands them over; the runner's recorder journals them.
    """

    stats: StreamStats

    def take_events(self) -> list[dict]:
        """The driver events since the last call, oldest first: ``{"event": name, "level": "info" | "warning"
        | "error", "message": text, ...fields}``."""
        events = self.__dict__.get("_driver_events")
        if not events:
            return []
        out = list(events)
        events.clear()
        return out

    def _event(self, name: str, level: str = "info", **fields) -> None:
        """Queue a driver event (see :meth:`take_events`); at most 10 000 are kept (the oldest go)."""
        events = self.__dict__.setdefault("_driver_events", collections.deque(maxlen=10_000))
        events.append({"event": name, "level": level, **fields})

    @abstractmethod
    def open(self) -> None:
        """Open the port or bus and bring the device to a known (configuration) state."""

    @abstractmethod
    def device_info(self) -> DeviceInfo:
        """Identity of the device (serial, model, firmware)."""

    @abstractmethod
    def configure(self, rate_hz: float) -> None:
        """Request raw accelerations, rates, temperature, counters and status at ``rate_hz``."""

    @abstractmethod
    def start(self) -> None:
        """Start streaming (measurement state)."""

    @abstractmethod
    def read(self, timeout_s: float = 1.0) -> ImuSample:
        """The next sample; raises DriverTimeout after ``timeout_s`` s without one, Disconnected, ..."""

    def read_batch(self, timeout_s: float = 1.0) -> SampleBatch:
        """The samples that have arrived, at least one (waiting up to ``timeout_s`` for it), as arrays; the
        same samples, in the same order, as ``read()`` gives one by one (the two may be mixed). Drivers that
        decode many samples at once override it; this default reads one."""
        return SampleBatch.of([self.read(timeout_s)])

    def samples(self, timeout_s: float = 1.0) -> Iterator[ImuSample]:
        """Samples for as long as the caller iterates."""
        while True:
            yield self.read(timeout_s)

    @abstractmethod
    def stop(self) -> None:
        """Stop streaming (back to the configuration state)."""

    @abstractmethod
    def close(self) -> None:
        """Release the port or bus. Safe to call twice."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------- turntable
class LimitExceeded(ValueError):
    """A turntable command (or a limit) refused before anything moved: the message names the value and the limit."""


def _finite(value, what: str, unit: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise LimitExceeded(f"{what} must be a number ({unit}), got {value!r}") from None
    if not math.isfinite(x):
        raise LimitExceeded(f"{what} must be a finite number ({unit}), got {value!r}")
    return x


@dataclass(frozen=True)
class TableLimits:
    """What a turntable may be asked to do (DESIGN.md section 8): the station states them (``table: {max_rate,
    max_accel, max_segment, max_run}``), each driver has safe defaults; ``benchctl check``/``run`` refuse plans
    beyond them and the table drivers refuse commands beyond them as the last line of defence.

    max_rate_rad_s: largest |table rate| (rad/s); max_accel_rad_s2: largest ramp acceleration (rad/s^2), and
    min_accel_rad_s2 the smallest (a slower ramp never ends in practice); max_segment_s: longest single step
    (s); max_run_s: longest whole run (s).

    Every value must be finite and > 0 (min_accel <= max_accel); the ``check_*`` methods refuse a command beyond
    a limit, or NaN, inf or a negative value, with :class:`LimitExceeded` naming the value and the limit."""

    max_rate_rad_s: float = 20.0
    max_accel_rad_s2: float = 20.0
    min_accel_rad_s2: float = 1e-3
    max_segment_s: float = 3600.0
    max_run_s: float = 8 * 3600.0

    def __post_init__(self):
        for name in ("max_rate_rad_s", "max_accel_rad_s2", "min_accel_rad_s2", "max_segment_s", "max_run_s"):
            value = _finite(getattr(self, name), f"table limit {name}", "> 0")
            if value <= 0:
                raise LimitExceeded(f"table limit {name} must be > 0, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        if self.min_accel_rad_s2 > self.max_accel_rad_s2:
            raise LimitExceeded(f"table limit min_accel_rad_s2 {self.min_accel_rad_s2} rad/s^2 is above "
                                f"max_accel_rad_s2 {self.max_accel_rad_s2} rad/s^2")

    @classmethod
    def coerce(cls, limits) -> "TableLimits":
        """``limits`` as TableLimits: one already, or a mapping of its field names (a station file's values)."""
        if isinstance(limits, cls):
            return limits
        if isinstance(limits, dict):
            unknown = set(limits) - set(cls.__dataclass_fields__)
            if unknown:
                raise LimitExceeded(f"unknown table limit(s) {sorted(unknown)}; expected "
                                    f"{', '.join(cls.__dataclass_fields__)}")
            return cls(**limits)
        raise LimitExceeded(f"table limits must be TableLimits or a mapping, got {limits!r}")

    def check_rate(self, rate_rad_s: float) -> float:
        """``rate_rad_s`` as float when |rate| <= max_rate_rad_s, else LimitExceeded."""
        rate = _finite(rate_rad_s, "table rate", "rad/s")
        if abs(rate) > self.max_rate_rad_s:
            raise LimitExceeded(f"table rate {rate_rad_s!r} rad/s is beyond the limit max_rate "
                                f"{self.max_rate_rad_s:g} rad/s")
        return rate

    def check_accel(self, accel_rad_s2: float) -> float:
        """``accel_rad_s2`` as float when min_accel <= accel <= max_accel, else LimitExceeded."""
        accel = _finite(accel_rad_s2, "table acceleration", "rad/s^2")
        if accel <= 0:
            raise LimitExceeded(f"table acceleration {accel_rad_s2!r} rad/s^2 must be > 0")
        if accel > self.max_accel_rad_s2:
            raise LimitExceeded(f"table acceleration {accel_rad_s2!r} rad/s^2 is beyond the limit max_accel "
                                f"{self.max_accel_rad_s2:g} rad/s^2")
        if accel < self.min_accel_rad_s2:
            raise LimitExceeded(f"table acceleration {accel_rad_s2!r} rad/s^2 is below the limit min_accel "
                                f"{self.min_accel_rad_s2:g} rad/s^2 (the ramp would not end in practice)")
        return accel

    def clamp_accel(self, accel_rad_s2: float | None, fallback_rad_s2: float) -> float:
        """An acceleration for a *stop*, which is never refused: NaN/None/<= 0 -> ``fallback``, then clamped
        into [min_accel, max_accel]."""
        try:
            accel = float(accel_rad_s2)
        except (TypeError, ValueError):
            accel = math.nan
        if not math.isfinite(accel) or accel <= 0:
            accel = fallback_rad_s2
        return min(max(accel, self.min_accel_rad_s2), self.max_accel_rad_s2)

    def _check_duration(self, seconds: float, what: str, limit_name: str, limit: float) -> float:
        value = _finite(seconds, what, "s")
        if value < 0:
            raise LimitExceeded(f"{what} {seconds!r} s must be >= 0")
        if value > limit:
            raise LimitExceeded(f"{what} {seconds!r} s is beyond the limit {limit_name} {limit:g} s")
        return value

    def check_segment(self, seconds: float, what: str = "segment duration") -> float:
        """One step's duration (s) when 0 <= seconds <= max_segment_s, else LimitExceeded."""
        return self._check_duration(seconds, what, "max_segment", self.max_segment_s)

    def check_run(self, seconds: float, what: str = "run duration") -> float:
        """A whole run's duration (s) when 0 <= seconds <= max_run_s, else LimitExceeded."""
        return self._check_duration(seconds, what, "max_run", self.max_run_s)

    def check_timeout(self, seconds: float, what: str = "timeout") -> float:
        """A wait (s): finite and > 0 (a wait is not a motion, so no table limit bounds it)."""
        value = _finite(seconds, what, "s")
        if value <= 0:
            raise LimitExceeded(f"{what} {seconds!r} s must be > 0")
        return value


@dataclass(frozen=True)
class TableState:
    """Turntable feedback. t: s (driver clock); angle_rad and rate_rad_s about the shaft (positive: right-handed
    about s1); enabled: closed loop; fault: the drive's error in words, or None."""

    t: float
    angle_rad: float
    rate_rad_s: float
    enabled: bool
    fault: str | None = None


class TurntableDriver(ABC):
    """A rate-controlled turntable motor."""

    @abstractmethod
    def connect(self) -> None:
        """Open the bus and check that the drive answers (heartbeat)."""

    @abstractmethod
    def enable(self) -> None:
        """Clear errors and enter closed-loop velocity control at zero rate."""

    @abstractmethod
    def set_rate(self, rate_rad_s: float, accel_rad_s2: float) -> None:
        """Command a table rate (rad/s), reached with an acceleration limit (rad/s^2). Returns at once."""

    @abstractmethod
    def stop(self, accel_rad_s2: float | None = None, timeout_s: float = 30.0) -> None:
        """Controlled stop: ramp to zero rate and wait until the rate feedback is near zero."""

    @abstractmethod
    def disable(self) -> None:
        """Leave closed loop (motor idle, unpowered)."""

    @abstractmethod
    def emergency_stop(self) -> None:
        """Stop now by the fastest means the drive has (estop / disable); never raises."""

    @abstractmethod
    def state(self) -> TableState:
        """Latest feedback; raises TableFault when the drive faulted or its heartbeat is missing."""

    @abstractmethod
    def close(self) -> None:
        """Release the bus. Safe to call twice."""


@contextlib.contextmanager
def table_safe_state(table: TurntableDriver, log_fn=log.warning):
    """Yield ``table``; on leaving, whatever happened inside, bring it to rest and disable it.

    A controlled stop is tried first; if that fails (fault, lost bus) the emergency stop is used. The context
    never swallows the original exception.
    """
    try:
        yield table
    finally:
        try:
            table.stop()
            table.disable()
        except BaseException as exc:  # noqa: BLE001 - the last line must run whatever the failure
            log_fn(f"controlled stop failed ({exc}); emergency stop")
            table.emergency_stop()
