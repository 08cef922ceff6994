"""The IMU recorder thread: every sample from the driver into ``imu.csv``, with gaps counted and the IMU
clock related to the host clock (segment boundaries are taken on the IMU's own clock)."""

from __future__ import annotations

import collections
import math
import threading
import time
from typing import Callable

import numpy as np

from benchctl.errors import BenchFault, RunAborted
from benchctl.recording import RecordingWriter
from drivers.base import ImuSample, SampleBatch

class _Block:
    """Samples waiting to be written: ``t`` (s, offset applied) and the drivers.base.SampleBatch."""

    __slots__ = ("t", "batch")

    def __init__(self, t: np.ndarray, batch: SampleBatch):
        self.t, self.batch = t, batch

    @classmethod
    def of_rows(cls, rows: list) -> "_Block":
        """From ``_take``'s (t, accel, gyro, temperature, counter, status) tuples."""
        batch = SampleBatch.of(ImuSample(*r) for r in rows)
        return cls(batch.t, batch)


class ImuRecorder:
    """Reads the IMU in a thread and appends every sample to the run directory (flushed in small batches).

    ``time_offset_s`` is added to the IMU's sample times (non-zero only when a resumed run's new IMU session
    started its clock before the recorded data ended; the journal says so). Gaps (packet counter jumps or a
    sample interval over 1.5 periods) are reported through ``on_event``, and so are the driver's own events
    (``take_events``: a sample whose time was repaired, ...); a read error ends the thread and is kept in
    ``error`` for the runner.

    ``pause()``: while the IMU is in a technician's hands between mountings its samples are read (the driver's
    buffers must not fill) but neither written nor kept, so a wait of an hour costs what a wait of a minute
    does; the clock relation and the packet counter still follow them, so ``resume()`` reports no gap.
    """

    RECENT_WINDOW_S = 600.0

    def __init__(self, imu, writer: RecordingWriter, sample_rate_hz: float, on_event: Callable[..., None],
                 *, clock=None, time_offset_s: float = 0.0, batch_wall_s: float = 0.05, read_timeout_s: float = 1.0):
        self.imu = imu
        self.clock = clock
        self.writer = writer
        self.period_s = 1.0 / sample_rate_hz
        self.on_event = on_event
        self.time_offset_s = time_offset_s
        self.batch_wall_s = batch_wall_s
        self.read_timeout_s = read_timeout_s
        self.error: BaseException | None = None
        self.gaps: list[tuple[float | None, float]] = []  # (last sample before, first sample after), IMU clock s
        self.n_samples = 0
        self.n_gaps = 0
        self.lost_samples = 0
        self.latest_t: float | None = None
        self.first_t: float | None = None
        # The last RECENT_WINDOW_S of sample times and |gyro| (rad/s): segment boundaries are looked up here, so
        # the window must outlast any backlog of samples still on their way (an overloaded host).
        window = max(4096, int(self.RECENT_WINDOW_S * sample_rate_hz))
        self._recent: collections.deque[float] = collections.deque(maxlen=window)
        self._recent_rate: collections.deque[float] = collections.deque(maxlen=window)
        # The least (host clock at arrival - IMU time) over the session: the clock offset plus the least transport
        # latency. Over the whole session, not a window: a backlog (an overloaded host, a fast virtual clock) can
        # last minutes and must not pass for an offset. A real IMU's clock drift against the host (~1e-4) then
        # errs only towards later segment starts (an IMU clock slower than the host's), by far less than the
        # settling times; an IMU clock faster than the host's lowers the minimum as it goes.
        self._min_arrival_offset: float | None = None
        self._buffer: list = []
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_counter: int | None = None
        self._last_rate = 0.0
        self.paused = False
        self.last_sample: tuple | None = None  # (t s, accel m/s^2, gyro rad/s) of the latest sample, for displays
        self.n_paused = 0  # samples read while paused (not written)
        self._resume_from: float | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="imu-recorder", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.flush()

    def _driver_events(self) -> None:
        """Journal what the driver reported (drivers.base.ImuDriver.take_events)."""
        take = getattr(self.imu, "take_events", None)
        for entry in take() if take is not None else ():
            entry = dict(entry)
            self.on_event(entry.pop("event", "imu_driver_event"), level=entry.pop("level", "info"), **entry)

    def pause(self) -> None:
        with self._lock:
            self.paused = True
        self.flush()

    def resume(self, from_t: float | None = None) -> int:
        """Write samples again, those measured at or after ``from_t`` (IMU clock, s; samples of the pause that
        arrive late, as from a lagging host, are dropped too); returns how many were dropped so far."""
        with self._lock:
            self.paused = False
            self._resume_from = from_t
            dropped, self.n_paused = self.n_paused, 0
        return dropped

    def _run(self) -> None:
        last_flush = time.monotonic()
        read_batch = getattr(self.imu, "read_batch", None)  # drivers.base.ImuDriver: many samples as arrays
        try:
            while not self._stop.is_set():
                if read_batch is not None:
                    self._take_batch(read_batch(self.read_timeout_s))
                else:
                    self._take(self.imu.read(self.read_timeout_s))
                self._driver_events()
                if time.monotonic() - last_flush >= self.batch_wall_s:
                    self.flush()
                    last_flush = time.monotonic()
        except BaseException as exc:  # noqa: BLE001 - handed to the runner, which decides
            if not self._stop.is_set():
                self.error = exc
        finally:
            self.flush()
            self._driver_events()
            with self._cond:
                self._cond.notify_all()

    def _take(self, s) -> None:
        t = float(s.t) + self.time_offset_s
        arrival = self.clock.now() if self.clock is not None else None
        with self._cond:
            self.last_sample = (t, s.accel, s.gyro)
            if arrival is not None:
                offset = arrival - t
                if self._min_arrival_offset is None or offset < self._min_arrival_offset:
                    self._min_arrival_offset = offset
            prev = self.latest_t
            if prev is not None and t <= prev:
                self.on_event("imu_time_not_increasing", level="warning", t=t, previous_t=prev,
                              message=f"IMU sample at t = {t} s is not after {prev} s; dropped")
                return
            if self.paused or (self._resume_from is not None and t < self._resume_from):
                # follow the stream, write nothing (see the class docstring)
                self.latest_t = t
                self._last_counter = None if s.counter is None else int(s.counter)
                self.n_paused += 1
                self._cond.notify_all()
                return
            gap_samples = 0
            if s.counter is not None and self._last_counter is not None:
                step = (int(s.counter) - self._last_counter) & 0xFFFF
                gap_samples = step - 1 if step > 1 else 0
            elif prev is not None and t - prev > 1.5 * self.period_s:
                gap_samples = int(round((t - prev) / self.period_s)) - 1
            if s.counter is not None:
                self._last_counter = int(s.counter)
            if gap_samples > 0:
                self.n_gaps += 1
                self.lost_samples += gap_samples
                self.gaps.append((prev, t))
            self._buffer.append((t, s.accel, s.gyro, s.temperature, s.counter, s.status))
            self.latest_t = t
            if self.first_t is None:
                self.first_t = t
            self._recent.append(t)
            self._recent_rate.append(math.sqrt(sum(x * x for x in s.gyro)))
            self.n_samples += 1
            self._cond.notify_all()
        if gap_samples > 0:
            self.on_event("imu_gap", level="warning", t=t, previous_t=prev, lost_samples=gap_samples,
                          message=f"{gap_samples} IMU sample(s) missing before t = {t:.4f} s")

    def _take_batch(self, batch) -> None:
        """``_take`` for a drivers.base.SampleBatch, with array operations (a 2 kHz stream, a fast virtual
        clock): the same checks, counts, events and rows as taking its samples one by one."""
        if len(batch) <= 1:
            for s in batch.samples():
                self._take(s)
            return
        t = batch.t + self.time_offset_s
        arrival = self.clock.now() if self.clock is not None else None
        events = []  # (index in the batch, name, fields): journaled after the lock, in sample order
        with self._cond:
            self._take_arrays(t, batch, arrival, events)
        self._journal(events)

    def _take_arrays(self, t: np.ndarray, data: SampleBatch, arrival, events: list) -> None:
        """The body of _take_batch, under the lock; events to journal go to ``events``."""
        self.last_sample = (float(t[-1]), tuple(data.accel[-1].tolist()), tuple(data.gyro[-1].tolist()))
        if arrival is not None:
            offset = arrival - float(t.max())
            if self._min_arrival_offset is None or offset < self._min_arrival_offset:
                self._min_arrival_offset = offset
        prev = self.latest_t
        before = np.maximum.accumulate(np.concatenate(([-np.inf if prev is None else prev], t[:-1])))
        keep = t > before
        index = np.arange(len(t))
        if not keep.all():
            for i in np.flatnonzero(~keep):
                events.append((i, "imu_time_not_increasing", dict(
                    t=float(t[i]), previous_t=float(before[i]),
                    message=f"IMU sample at t = {t[i]} s is not after {before[i]} s; dropped")))
            t, data, index = t[keep], data.select(keep), index[keep]
        # paused, or measured before resume()'s from_t: follow the stream, write nothing (see the class docstring);
        # t increases, so these are a prefix of the batch
        held = len(t) if self.paused else int(np.searchsorted(t, self._resume_from)) if \
            self._resume_from is not None else 0
        if held:
            self.latest_t = prev = float(t[held - 1])
            self._last_counter = None if data.counter[held - 1] < 0 else int(data.counter[held - 1])
            self.n_paused += held
            self._cond.notify_all()
            t, data, index = t[held:], data.select(slice(held, None)), index[held:]
        if not len(t):
            return
        counter = data.counter
        # the last counter before each sample (a sample without one keeps the one before), as _take follows it
        known = np.concatenate(([-1 if self._last_counter is None else self._last_counter], counter))
        last = np.where(known >= 0, np.arange(len(known)), 0)
        np.maximum.accumulate(last, out=last)
        self._last_counter = None if known[last[-1]] < 0 else int(known[last[-1]])
        before_c = known[last[:-1]]
        t_before = np.concatenate(([np.nan if prev is None else prev], t[:-1]))
        by_counter = (counter >= 0) & (before_c >= 0)
        step = (counter - before_c) & 0xFFFF
        with np.errstate(invalid="ignore"):
            late = ~by_counter & (t - t_before > 1.5 * self.period_s)
        gap = np.where(by_counter & (step > 1), step - 1, 0)
        if late.any():
            gap[late] = np.rint((t[late] - t_before[late]) / self.period_s).astype(np.int64) - 1
        for i in np.flatnonzero(gap > 0):
            p = None if np.isnan(t_before[i]) else float(t_before[i])
            self.n_gaps += 1
            self.lost_samples += int(gap[i])
            self.gaps.append((p, float(t[i])))
            events.append((index[i], "imu_gap", dict(
                t=float(t[i]), previous_t=p, lost_samples=int(gap[i]),
                message=f"{int(gap[i])} IMU sample(s) missing before t = {float(t[i]):.4f} s")))
        self._buffer.append(_Block(t, data))
        self.latest_t = float(t[-1])
        if self.first_t is None:
            self.first_t = float(t[0])
        self._recent.extend(t.tolist())
        self._recent_rate.extend(np.sqrt((data.gyro ** 2).sum(axis=1)).tolist())
        self.n_samples += len(t)
        self._cond.notify_all()

    def _journal(self, events: list) -> None:
        for _, name, fields in sorted(events, key=lambda e: e[0]):
            self.on_event(name, level="warning", **fields)

    def flush(self) -> None:
        """Write every buffered sample to imu.csv (flushed)."""
        with self._lock:
            rows, self._buffer = self._buffer, []
            if not rows:
                return
            blocks, singles = [], []
            for r in rows + [None]:  # runs of single samples (``_take``) become blocks, order kept
                if not isinstance(r, tuple) and singles:
                    blocks.append(_Block.of_rows(singles))
                    singles = []
                if isinstance(r, _Block):
                    blocks.append(r)
                elif r is not None:
                    singles.append(r)
            t = np.concatenate([b.t for b in blocks])
            data = SampleBatch.concat([b.batch for b in blocks])
            self.writer.append_imu(t, data.accel, data.gyro, temp=data.temperature, counter=data.counter,
                                   status=data.status)

    def imu_time_of(self, host_t: float) -> float:
        """The IMU clock reading at host clock time ``host_t``: earlier than the truth by at most the least
        transport latency seen, or later by the drift since then of an IMU clock slower than the host's (see
        ``_min_arrival_offset``)."""
        with self._lock:
            if self._min_arrival_offset is None:
                raise RunAborted("no IMU sample yet to relate the IMU clock to the host clock")
            return host_t - self._min_arrival_offset

    def wait_after(self, t_mark: float | None, timeout_wall_s: float, check: Callable[[], None]) -> float:
        """The time of the first sample after ``t_mark`` (any sample if None), waiting for it if need be.

        Raises BenchFault when no sample at all arrives for ``timeout_wall_s`` of wall time (the IMU went silent);
        an IMU whose samples still arrive, only late (a loaded host behind a fast virtual clock), is waited for:
        the deadline restarts with every sample that arrives."""
        deadline = time.monotonic() + timeout_wall_s
        seen = self.n_samples
        while True:
            with self._cond:
                if self.latest_t is not None and (t_mark is None or self.latest_t > t_mark):
                    if t_mark is None:
                        return self.latest_t
                    for t in self._recent:
                        if t > t_mark:
                            return t
                self._cond.wait(0.02)
                if self.n_samples != seen:
                    seen, deadline = self.n_samples, time.monotonic() + timeout_wall_s
            check()
            if time.monotonic() > deadline:
                # the IMU went silent: the bench's fault (exit 3), not the DUT's
                raise BenchFault(f"no IMU sample after t = {t_mark} s: none arrived for {timeout_wall_s} s of wall "
                                 "time")

    def mean_rate(self, t0: float, t1: float) -> float | None:
        """Mean |gyro| (rad/s) of the recent samples with t0 <= t <= t1, or None if there are none."""
        with self._lock:
            values = [w for t, w in zip(self._recent, self._recent_rate) if t0 <= t <= t1]
        return sum(values) / len(values) if values else None

    def last_at_or_before(self, t_limit: float) -> float:
        with self._lock:
            best = None
            for t in reversed(self._recent):
                if t <= t_limit:
                    best = t
                    break
        if best is None:
            raise RunAborted(f"no IMU sample at or before t = {t_limit} s in the recent window")
        return best
