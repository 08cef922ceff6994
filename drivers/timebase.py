"""The device's own time base, checked against its sample counter and the configured rate, not trusted.

Every IMU driver stamps samples with the device's clock (Xbus SampleTimeFine, MTi CAN SampleTime, a board's
time column). One corrupted time value that still passes the frame's checksum (two byte errors that cancel in
an 8-bit sum: about 1 in 256 corrupted frames) would otherwise move every later time stamp. :class:`TimeBase`
therefore accepts a sample only when its time step and its counter step from the last accepted sample (the
*anchor*) agree with the configured rate::

    k = counter step (mod the counter's modulus, plus whole wraps the time step calls for)
    consistent  <=>  |dT - k P| <= tolerance_ticks + rel_tolerance * k P,   k >= 1

(dT: time step in ticks, modulo the time's wrap; P = tick_hz / rate, the sample period in ticks). Without a
counter, k = round(dT / P). A sample that disagrees is held until a later one shows which side is right:

A sample after a gap (k > 1) is taken once the sample after it follows on from it, so that a corrupted time
cannot pass for a gap.

* a later sample follows on from the anchor: the held ones are outliers between the two. An outlier whose
  counter lies between them gets its time from the counter (``anchor + dc P``, *time repaired*); one whose time
  lies on the grid between them keeps its time and gets its counter from it (*counter repaired*); any other is
  dropped (*dropped*), and the gap it leaves is counted as lost;
* ``lookahead`` samples in a row disagree with the anchor but agree with each other: the device's time base
  itself jumped (a reset, a second device on the line). That is not repaired: :class:`TimeBaseError`.

The first samples after a (re)start have no anchor: the first two consecutive samples that agree with each
other become it, and samples before them are repaired backwards from it by their counters (or dropped).

Every repaired or dropped sample is reported through ``on_event`` (the runner journals driver events) and
counted; more than ``max_inconsistent`` of them among the last ``window`` samples (default 10 in 1000, 1 %)
means the stream cannot be trusted: :class:`TimeBaseError`, and the run aborts with that reason. A stream of
checksum-valid corruption every 500 frames (0.2 %) stays under the bound and loses no sample.

The checks run in pure Python per sample (:meth:`TimeBase.push`) or over numpy arrays of many samples
(:meth:`TimeBase.process`, the vectorised serial path), with the same result.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from drivers.base import ProtocolError


class TimeBaseError(ProtocolError):
    """The device's time base cannot be trusted: it jumped, or too many samples disagreed with the counter."""


@dataclass
class TimeBaseCounts:
    """What the check did, per stream: ``repaired_time`` (time taken from the counter), ``repaired_counter``
    (counter taken from the time), ``dropped`` (neither could be trusted), ``gaps``/``lost`` (counter
    discontinuities among accepted samples and the samples they miss, dropped ones included)."""

    repaired_time: int = 0
    repaired_counter: int = 0
    dropped: int = 0
    gaps: int = 0
    lost: int = 0

    @property
    def inconsistent(self) -> int:
        return self.repaired_time + self.repaired_counter + self.dropped


class _Held:
    """A sample not decided yet: raw time, counter (None: none), the caller's item."""

    __slots__ = ("raw", "counter", "item")

    def __init__(self, raw, counter, item):
        self.raw, self.counter, self.item = raw, counter, item


class TimeBase:
    """Checks and unwraps one stream's device times (see the module docstring).

    ``tick_hz``: ticks of the raw time per second (10 000 for SampleTimeFine); ``time_modulus``: where the raw
    time wraps (2^32; None: it does not); ``counter_modulus``: where the counter wraps (2^16; None: no counter);
    ``tolerance_ticks``, ``rel_tolerance``: the accepted disagreement, ``tolerance_ticks + rel_tolerance * k
    P`` (a device's time stamps may jitter by a tick or so; a board's time stamps may come from another clock
    than its sample rate: ``rel_tolerance`` is that clock mismatch, 0 when one clock makes both);
    ``max_inconsistent`` in ``window`` samples: the bound past which the stream is refused; ``lookahead``:
    consecutive samples that must disagree with the anchor (and agree with each other) before the time base is
    declared to have jumped; ``where``: the port or bus, for messages; ``on_event(name, level=..., **fields)``.
    """

    def __init__(self, tick_hz: float, *, time_modulus: int | None = 1 << 32, counter_modulus: int | None = 1 << 16,
                 tolerance_ticks: float = 2.0, rel_tolerance: float = 0.0, max_inconsistent: int = 10,
                 window: int = 1000, lookahead: int = 3, where: str = "IMU",
                 on_event: Callable[..., None] | None = None):
        self.tick_hz = float(tick_hz)
        self.time_modulus = time_modulus
        self.counter_modulus = counter_modulus
        self.tolerance_ticks = float(tolerance_ticks)
        self.rel_tolerance = float(rel_tolerance)
        self.max_inconsistent = int(max_inconsistent)
        self.window = int(window)
        self.lookahead = max(2, int(lookahead))
        self.where = where
        self.on_event = on_event or (lambda name, **fields: None)
        self.period_ticks: float | None = None
        self._steps = np.arange(1, 1025, dtype=np.int64)
        self.reset()

    # ------------------------------------------------------------------ state
    def set_rate(self, rate_hz: float) -> None:
        """The configured output rate (Hz): the sample period the times are checked against."""
        self.period_ticks = self.tick_hz / float(rate_hz)

    def reset(self) -> None:
        """A new session (port opened): forget everything, the time line included."""
        self._base: tuple | None = None  # (raw, ticks) of the last accepted sample: unwraps the next anchor
        self.restart()

    def restart(self) -> None:
        """A new measurement period: the counter may jump, so the next samples need a new anchor; the time line
        goes on (the device clock keeps running between periods)."""
        self._anchor: tuple | None = None  # (raw, counter, ticks) of the last accepted sample
        self._held: list[_Held] = []
        self.counts = TimeBaseCounts()
        self.error: TimeBaseError | None = None
        self._seen = 0
        self._recent_bad: collections.deque[int] = collections.deque()

    @property
    def held(self) -> int:
        """Samples waiting for a later one to decide them."""
        return len(self._held)

    # ------------------------------------------------------------------ the rule
    def _dt(self, raw0, raw1):
        dt = raw1 - raw0
        return dt % self.time_modulus if self.time_modulus else dt

    def _tolerance(self, k: int) -> float:
        return self.tolerance_ticks + self.rel_tolerance * k * self.period_ticks

    def step(self, raw0, counter0, raw1, counter1) -> int | None:
        """Samples from (raw0, counter0) to (raw1, counter1), or None if time and counter disagree."""
        period = self.period_ticks
        dt = self._dt(raw0, raw1)
        if dt <= 0:
            return None
        modulus = self.counter_modulus
        if modulus and counter0 is not None and counter1 is not None:
            dc = (counter1 - counter0) % modulus
            wraps = max(round((dt / period - dc) / modulus), 0 if dc else 1)  # a gap longer than the counter
            k = dc + wraps * modulus
            if wraps and self._tolerance(k) >= modulus * period / 4:
                return None  # the counter cannot tell how many times it wrapped
        else:
            k = round(dt / period)
            if k < 1:
                return None
        return k if abs(dt - k * period) <= self._tolerance(k) else None

    # ------------------------------------------------------------------ accept / repair
    def _ticks_of(self, raw):
        """Unwrapped ticks of a new anchor's raw time (continuing the time line of the last session)."""
        if self._base is None:
            return raw
        base_raw, base_ticks = self._base
        return base_ticks + self._dt(base_raw, raw)

    def _release(self, held: _Held, ticks, counter, k: int | None, out: list) -> None:
        self._anchor = (held.raw, counter, ticks)
        self._base = (held.raw, ticks)
        if k is not None and k > 1:
            self.counts.gaps += 1
            self.counts.lost += k - 1
        out.append((held.item, ticks, counter))

    def _accept(self, held: _Held, k: int | None, out: list) -> None:
        if self._anchor is None:
            ticks = self._ticks_of(held.raw)
        else:
            ticks = self._anchor[2] + self._dt(self._anchor[0], held.raw)
        self._release(held, ticks, held.counter, k, out)

    def _bad(self, what: str, held: _Held, level: str = "warning", **fields) -> None:
        self._recent_bad.append(self._seen)
        self.on_event(f"imu_time_{what}", level=level, counter=held.counter, raw_time=held.raw, **fields)

    def _repair_between(self, held: _Held, k_total: int, out: list) -> None:
        """``held`` lies between the anchor and a later sample ``k_total`` samples after it: place it by its
        counter or by its time, whichever alone fits; else drop it."""
        raw_a, counter_a, ticks_a = self._anchor
        period = self.period_ticks
        by_counter = None
        modulus = self.counter_modulus
        if modulus and held.counter is not None and counter_a is not None:
            dc = (held.counter - counter_a) % modulus
            if 1 <= dc < k_total:
                by_counter = dc
        by_time = None
        dt = self._dt(raw_a, held.raw)
        k_t = round(dt / period) if dt > 0 else 0
        if 1 <= k_t < k_total and abs(dt - k_t * period) <= self._tolerance(k_t):
            by_time = k_t
        if by_counter is not None and by_counter == by_time:  # it was right: a gap held until it was confirmed
            self._release(held, ticks_a + dt, held.counter, by_time, out)
        elif by_counter is not None and by_time is None:
            offset = round(by_counter * period)
            ticks = ticks_a + offset
            self.counts.repaired_time += 1
            t_s = ticks / self.tick_hz
            self._bad("repaired", held, t=t_s, message=(
                f"{self.where}: sample {held.counter}: its time ({held.raw} ticks) disagrees with its counter "
                f"and the configured rate; time taken from the counter (t = {t_s:.6f} s)"))
            raw = raw_a + offset
            if self.time_modulus:
                raw %= self.time_modulus
            self._release(_Held(raw, held.counter, held.item), ticks, held.counter, by_counter, out)
        elif by_time is not None and by_counter is None:
            counter = (counter_a + by_time) % modulus if modulus and counter_a is not None else held.counter
            self.counts.repaired_counter += 1
            ticks = ticks_a + dt
            self._bad("counter_repaired", held, t=ticks / self.tick_hz, repaired_counter=counter, message=(
                f"{self.where}: sample at t = {ticks / self.tick_hz:.6f} s: its counter {held.counter} disagrees "
                f"with its time and the configured rate; counter taken from the time ({counter})"))
            self._release(_Held(held.raw, counter, held.item), ticks, counter, by_time, out)
        else:
            self._drop(held, "between two samples it does not fit between")

    def _drop(self, held: _Held, why: str) -> None:
        self.counts.dropped += 1
        self._bad("dropped", held, message=(
            f"{self.where}: sample with counter {held.counter} and time {held.raw} ticks dropped: neither fits "
            f"the counter and the configured rate ({why})"))

    def _repair_before(self, held: _Held, anchor: _Held, out: list) -> bool:
        """Before the first anchor of a period: place ``held`` by its counter, counting back from ``anchor``."""
        modulus = self.counter_modulus
        if not (modulus and held.counter is not None and anchor.counter is not None):
            return False
        dc = (anchor.counter - held.counter) % modulus
        if not 1 <= dc <= self.lookahead + 1:
            return False
        ticks = self._ticks_of(anchor.raw) - round(dc * self.period_ticks)
        self.counts.repaired_time += 1
        self._bad("repaired", held, t=ticks / self.tick_hz, message=(
            f"{self.where}: sample {held.counter}: its time ({held.raw} ticks) disagrees with the samples after "
            f"it; time taken from the counter (t = {ticks / self.tick_hz:.6f} s)"))
        out.append((held.item, ticks, held.counter))
        return True

    # ------------------------------------------------------------------ scalar path
    def push(self, raw, counter, item: Any = None) -> list[tuple[Any, Any, Any]]:
        """One sample in; the samples decided by it out, in order, as ``(item, ticks, counter)`` (ticks:
        unwrapped, on the time line; counter: as received or repaired). Raises TimeBaseError."""
        if self.error is not None:
            raise self.error
        if self.period_ticks is None:
            raise ValueError(f"{self.where}: the time base needs the configured rate (set_rate) first")
        self._seen += 1
        self._held.append(_Held(raw, counter, item))
        out: list = []
        self._settle(out, final=False)
        self._check_bound()
        return out

    def flush(self) -> list[tuple[Any, Any, Any]]:
        """The stream ends (stop): decide the held samples with what is known."""
        out: list = []
        if self.period_ticks is not None and self.error is None:
            self._settle(out, final=True)
        self._held.clear()
        return out

    def _settle(self, out: list, final: bool) -> None:
        held = self._held
        while held:
            if self._anchor is None:
                if not self._settle_start(out, final):
                    return
                continue
            raw_a, counter_a, _ = self._anchor
            k = self.step(raw_a, counter_a, held[0].raw, held[0].counter)
            if k == 1 or (k is not None and (final or (len(held) > 1 and self.step(
                    held[0].raw, held[0].counter, held[1].raw, held[1].counter) is not None))):
                self._accept(held.pop(0), k, out)
                continue
            if k is not None and len(held) == 1:
                return  # a gap: taken once the next sample follows on from it (else it is an outlier)
            for j in range(1, len(held)):
                k_total = self.step(raw_a, counter_a, held[j].raw, held[j].counter)
                if k_total is not None:
                    for outlier in held[:j]:
                        self._repair_between(outlier, k_total, out)
                        k_total = self.step(*self._anchor[:2], held[j].raw, held[j].counter) or k_total
                    del held[:j]
                    break
            else:
                if len(held) < self.lookahead and not final:
                    return
                if final:  # the stream ended before a later sample could confirm either: a few samples on at most
                    self._repair_between(held.pop(0), self.lookahead + 2, out)
                    continue
                pairs = [i for i in range(len(held) - 1)
                         if self.step(held[i].raw, held[i].counter, held[i + 1].raw, held[i + 1].counter)]
                if pairs:
                    first = held[pairs[0]]
                    self.error = TimeBaseError(
                        f"{self.where}: the device's time base jumped: {len(held)} samples in a row (counter "
                        f"{first.counter}, time {first.raw} ticks on) agree with each other but not with the sample "
                        f"before (counter {counter_a}, time {raw_a} ticks); device reset or another device?")
                    self.on_event("imu_time_jump", level="error", message=str(self.error))
                    return
                self._drop(held.pop(0), "no later sample agrees with it")

    def _settle_start(self, out: list, final: bool) -> bool:
        """No anchor: the first consecutive pair that agrees becomes it. False: wait for more samples."""
        held = self._held
        pair = next((i for i in range(len(held) - 1)
                     if self.step(held[i].raw, held[i].counter, held[i + 1].raw, held[i + 1].counter)), None)
        if pair is None:
            if final:  # nothing to check against: the samples are taken as they are
                self._accept(held.pop(0), None, out)
                return True
            if len(held) < self.lookahead:
                return False
            self._drop(held.pop(0), "no sample after it agrees with it")
            return True
        anchor = held[pair]
        for early in held[:pair]:
            if not self._repair_before(early, anchor, out):
                self._drop(early, "it does not fit before the first samples that agree")
        del held[:pair]
        self._accept(held.pop(0), None, out)
        return True

    def _check_bound(self) -> None:
        recent = self._recent_bad
        while recent and recent[0] <= self._seen - self.window:
            recent.popleft()
        if self.error is None and len(recent) > self.max_inconsistent:
            self.error = TimeBaseError(
                f"{self.where}: {len(recent)} of the last {self.window} samples had a time that disagrees with "
                f"their counter and the configured rate (bound: {self.max_inconsistent}); the stream's time base is "
                f"not trusted (corrupted line, wrong rate or a device fault)")
            self.on_event("imu_time_untrusted", level="error", message=str(self.error))

    # ------------------------------------------------------------------ vectorised path
    def process(self, raw: np.ndarray, counter: np.ndarray | None, rows: np.ndarray):
        """Many samples at once: ``raw`` (int64), ``counter`` (int64, -1 for none; or None), ``rows`` the
        caller's records (a numpy array, one per sample). Returns ``(rows_out, ticks, counter_out)`` for the
        samples decided, in order (samples held by earlier calls may come first). The same result as
        :meth:`push` sample by sample; a run of samples that follow on one from the other (the usual case) is a
        handful of array operations. After an error is found the rest of the call's samples are not taken."""
        if self.error is not None:
            raise self.error
        n = len(raw)
        parts: list[tuple] = []
        i = 0
        while i < n and self.error is None:
            if self._anchor is not None and not self._held:
                ok, ticks, ks = self._consistent_prefix(raw[i:], None if counter is None else counter[i:])
                if ok:
                    self._take_prefix(raw, counter, i, ok, ticks, ks)
                    cnt = counter[i : i + ok] if counter is not None else np.full(ok, -1, np.int64)
                    parts.append((rows[i : i + ok], ticks, cnt))
                    i += ok
                    continue
            c = None if counter is None or counter[i] < 0 else int(counter[i])
            for item, t, cc in self.push(raw[i].item(), c, rows[i : i + 1]):
                parts.append((item, np.array([t], np.int64), np.array([-1 if cc is None else cc], np.int64)))
            i += 1
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return rows[:0], np.zeros(0, np.int64), np.zeros(0, np.int64)
        return tuple(np.concatenate(col) for col in zip(*parts))

    def process_fast(self, raw: np.ndarray, counter: np.ndarray | None) -> np.ndarray | None:
        """The usual case of :meth:`process` alone: every sample follows on from the one before (and nothing is
        held). Returns their ticks (the state moves on), or None with nothing changed: then call process()."""
        if self.error is not None or self._anchor is None or self._held or not len(raw):
            return None
        ok, ticks, ks = self._consistent_prefix(raw, counter)
        if ok != len(raw):
            return None
        self._take_prefix(raw, counter, 0, ok, ticks, ks)
        return ticks

    def _take_prefix(self, raw, counter, i: int, ok: int, ticks: np.ndarray, ks: np.ndarray) -> None:
        self._seen += ok
        lost = 0 if ks is None else int(ks.sum()) - ok  # None: no gap
        if lost:
            gaps = ks > 1
            self.counts.gaps += int(gaps.sum())
            self.counts.lost += lost
        last = i + ok - 1
        c_last = None if counter is None or counter[last] < 0 else int(counter[last])
        r_last, t_last = raw[last].item(), ticks[-1].item()
        self._anchor = (r_last, c_last, t_last)
        self._base = (r_last, t_last)
        self._check_bound()

    def _consistent_prefix(self, raw: np.ndarray, counter: np.ndarray | None):
        """(number of leading samples that follow on one from the other, their ticks, their steps)."""
        quick = self._all_on_the_grid(raw, counter)
        if quick is not None:
            return len(raw), quick, None
        raw_a, counter_a, ticks_a = self._anchor
        period = self.period_ticks
        dt = raw - np.concatenate(([raw_a], raw[:-1]))
        _wrap(dt, self.time_modulus)
        modulus = self.counter_modulus
        if modulus and counter is not None and counter_a is not None and counter.min() >= 0:
            k = counter - np.concatenate(([counter_a], counter[:-1]))
            _wrap(k, modulus)
        else:
            k = np.rint(dt / period).astype(np.int64)
        err = np.abs(dt - k * period)
        tolerance = self.tolerance_ticks + self.rel_tolerance * k * period if self.rel_tolerance else self.tolerance_ticks
        good = (k >= 1) & (err <= tolerance)
        if self.tolerance_ticks >= period:
            good &= dt > 0
        ok = len(raw) if good.all() else int(np.argmin(good))
        if ok and k[ok - 1] > 1:
            ok -= 1  # a gap is taken once the sample after it follows on (the scalar path decides this one)
        ticks = ticks_a + np.cumsum(dt[:ok])
        return ok, ticks, k[:ok]

    def _all_on_the_grid(self, raw: np.ndarray, counter: np.ndarray | None) -> np.ndarray | None:
        """The commonest case in few operations: no gap (counters anchor + 1, + 2, ...) and every time within
        half the tolerance of anchor + k P, which implies that every step is within the tolerance (so the
        result is the step-by-step rule's). Their ticks, or None (then the step-by-step rule decides)."""
        raw_a, counter_a, ticks_a = self._anchor
        modulus = self.counter_modulus
        if counter is None or counter_a is None or not modulus or self.rel_tolerance or \
                self.tolerance_ticks >= self.period_ticks:
            return None
        n = len(raw)
        if n > len(self._steps):
            self._steps = np.arange(1, 2 * n + 1, dtype=np.int64)
        steps = self._steps[:n]
        expected = counter_a + steps
        _wrap(expected, modulus)
        if not (counter == expected).all():
            return None
        dt = raw - raw_a
        _wrap(dt, self.time_modulus)
        err = dt - steps * self.period_ticks
        if np.abs(err, out=err).max() > self.tolerance_ticks / 2:
            return None
        return ticks_a + dt

def _wrap(values: np.ndarray, modulus: int | None) -> None:
    """values mod modulus, in place (a power of two by a mask: SampleTimeFine and the counters)."""
    if not modulus:
        return
    if modulus & (modulus - 1) == 0:
        values &= modulus - 1
    else:
        values %= modulus
