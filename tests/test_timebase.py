"""drivers.timebase: device times checked against the counter and the configured rate (issue 12 item 1)."""

import numpy as np
import pytest

from drivers.timebase import TimeBase, TimeBaseError

STF_HZ, RATE, P = 10_000, 2000, 5  # SampleTimeFine at 2 kHz: 5 ticks per sample


def stream(n, t0=1234, c0=0, period=P):
    k = np.arange(n, dtype=np.int64)
    return (t0 + period * k) % (1 << 32), (c0 + k) % (1 << 16)


def make(**kw):
    events = []
    tb = TimeBase(STF_HZ, on_event=lambda name, **f: events.append((name, f)), **kw)
    tb.set_rate(RATE)
    return tb, events


def push_all(tb, raw, counter):
    out = []
    for i, (r, c) in enumerate(zip(raw.tolist(), counter.tolist())):
        out += tb.push(r, c, i)
    return out


def valid_corruption(value: int, nbytes: int, rng) -> int:
    """Two bytes of a big-endian field changed by +d and -d: the 8-bit sum (the Xbus checksum) is unchanged."""
    b = bytearray(value.to_bytes(nbytes, "big"))
    i, j = rng.choice(nbytes, 2, replace=False)
    d = int(rng.integers(1, 256))
    b[i], b[j] = (b[i] + d) & 0xFF, (b[j] - d) & 0xFF
    assert sum(b) % 256 == sum(value.to_bytes(nbytes, "big")) % 256
    return int.from_bytes(b, "big")


def test_clean_stream_is_taken_as_is_scalar_and_vectorised():
    raw, counter = stream(3000)
    tb, events = make()
    out = push_all(tb, raw, counter)
    assert [i for i, _, _ in out] == list(range(3000)) and [t for _, t, _ in out] == raw.tolist()
    tb2, _ = make()
    rows, ticks, cnt = tb2.process(raw, counter, np.arange(3000))
    assert np.array_equal(rows, np.arange(3000)) and np.array_equal(ticks, raw) and np.array_equal(cnt, counter)
    assert tb.counts.inconsistent == tb2.counts.inconsistent == 0 and not events


@pytest.mark.parametrize("seed", range(3))
def test_checksum_valid_corruption_of_the_time_is_repaired_from_the_counter(seed):
    rng = np.random.default_rng(seed)
    raw, counter = stream(5000)
    bad = raw.copy()
    hit = list(range(0, 5000, 500))  # the very first sample too: repaired backwards from the next ones
    for k in hit:
        bad[k] = valid_corruption(int(raw[k]), 4, rng)
    tb, events = make()
    out = push_all(tb, bad, counter)
    assert [i for i, _, _ in out] == list(range(5000))  # nothing lost
    assert [t for _, t, _ in out] == raw.tolist()  # every time exact
    assert tb.counts.repaired_time == len(hit) and tb.counts.gaps == 0
    assert [f["counter"] for name, f in events if name == "imu_time_repaired"] == hit


def test_checksum_valid_corruption_of_the_counter_is_repaired_from_the_time():
    rng = np.random.default_rng(5)
    raw, counter = stream(2000)
    bad = counter.copy()
    for k in (100, 900, 1500):
        bad[k] = valid_corruption(int(counter[k]), 2, rng)
    tb, events = make()
    out = push_all(tb, raw, bad)
    assert [c for _, _, c in out] == counter.tolist() and [t for _, t, _ in out] == raw.tolist()
    assert tb.counts.repaired_counter == 3 and tb.counts.lost == 0
    assert {name for name, _ in events} == {"imu_time_counter_repaired"}


def test_a_sample_whose_time_and_counter_are_both_wrong_is_dropped_and_counted_lost():
    raw, counter = stream(100)
    raw[40], counter[40] = raw[40] + 100_000, counter[40] + 300
    tb, events = make()
    out = push_all(tb, raw, counter)
    assert [i for i, _, _ in out] == [i for i in range(100) if i != 40]
    assert tb.counts.dropped == 1 and tb.counts.gaps == 1 and tb.counts.lost == 1
    assert events[0][0] == "imu_time_dropped"


def test_gaps_wraps_and_long_gaps_are_consistent():
    raw, counter = stream(200, t0=(1 << 32) - 300, c0=65_500)  # both wrap inside
    keep = np.ones(200, bool)
    keep[50:60] = False  # ten lost frames
    raw, counter = raw[keep], counter[keep]
    # then a stall of 100 000 samples (50 s at 2 kHz): the counter wraps more than once in the gap
    raw = np.append(raw, (raw[-1] + P * np.array([100_001, 100_002])) % (1 << 32))
    counter = np.append(counter, (counter[-1] + np.array([100_001, 100_002])) % (1 << 16))
    tb, events = make()
    out = push_all(tb, raw, counter)
    ticks = np.array([t for _, t, _ in out])
    assert len(out) == len(raw) and not events
    assert np.all(np.diff(ticks) > 0) and ticks[-1] - ticks[0] == P * (199 + 100_002)  # unwrapped
    assert tb.counts.gaps == 2 and tb.counts.lost == 10 + 100_000


def test_a_time_base_that_jumps_is_an_error_not_a_repair():
    raw, counter = stream(100)
    raw[60:] += 7_777_777  # the device's clock jumped (a reset): every sample from there agrees with the next
    tb, events = make()
    with pytest.raises(TimeBaseError, match="jumped"):
        push_all(tb, raw, counter)
    assert tb.counts.inconsistent == 0 and events[-1][0] == "imu_time_jump"


def test_too_many_inconsistent_samples_abort_with_the_stated_bound():
    raw, counter = stream(3000)
    raw[::50] += 3000  # 2 % of the samples: over the bound of 10 in 1000
    tb, events = make()
    with pytest.raises(TimeBaseError, match=r"11 of the last 1000 samples .* \(bound: 10\)"):
        push_all(tb, raw, counter)
    tb2, _ = make()
    raw, counter = stream(10_000)
    raw[::500] += 3000  # 0.2 %: under the bound, all repaired
    assert len(push_all(tb2, raw, counter)) == 10_000 and tb2.counts.repaired_time == 20


def test_without_a_counter_a_time_off_the_grid_is_dropped():
    raw, _ = stream(100)
    raw[30] += 2
    raw[70] += (1 << 24)
    tb, _ = make(tolerance_ticks=0.5, rel_tolerance=0.0, counter_modulus=None)
    out = [x for i, r in enumerate(raw.tolist()) for x in tb.push(r, None, i)]
    assert [i for i, _, _ in out] == [i for i in range(100) if i not in (30, 70)]
    assert tb.counts.dropped == 2


def test_restart_keeps_the_time_line_and_flush_decides_the_held_samples():
    raw, counter = stream(20)
    tb, _ = make()
    out = push_all(tb, raw[:10], counter[:10])
    tb.restart()  # next measurement period: the counter restarts, the clock runs on
    later = (raw[10:] + 10_000) % (1 << 32)
    out += push_all(tb, later, np.arange(10, dtype=np.int64))
    assert [t for _, t, _ in out] == raw[:10].tolist() + later.tolist()
    tb.restart()
    assert tb.push(int(later[-1]) + 50, 0, "x") == []  # the first sample waits for a second to confirm it
    assert [item for item, _, _ in tb.flush()] == ["x"]


@pytest.mark.parametrize("seed", range(4))
def test_vectorised_path_equals_the_scalar_path(seed):
    """Random streams with gaps, corrupted times and counters, in random chunks: process() == push()."""
    rng = np.random.default_rng(100 + seed)
    n = 4000
    raw, counter = stream(n, t0=int(rng.integers(1 << 32)), c0=int(rng.integers(1 << 16)))
    keep = rng.random(n) > 0.01
    raw, counter = raw[keep].copy(), counter[keep].copy()
    for k in rng.choice(len(raw), 12, replace=False):
        if rng.random() < 0.6:
            raw[k] = valid_corruption(int(raw[k]), 4, rng)
        else:
            counter[k] = valid_corruption(int(counter[k]), 2, rng)
    scalar, _ = make()
    expected = push_all(scalar, raw, counter)
    vector, _ = make()
    rows, ticks, cnt = [], [], []
    cuts = np.sort(rng.choice(np.arange(1, len(raw)), 30, replace=False))
    for part in np.split(np.arange(len(raw)), cuts):
        r, t, c = vector.process(raw[part], counter[part], part)
        rows += r.tolist()
        ticks += t.tolist()
        cnt += c.tolist()
    assert rows == [i for i, _, _ in expected] and ticks == [t for _, t, _ in expected]
    assert cnt == [c for _, _, c in expected] and vector.counts == scalar.counts
    assert scalar.counts.inconsistent == 12


def test_jitter_within_the_tolerance_is_judged_step_by_step_on_both_paths():
    """A device whose times jitter about the grid: the quick whole-batch check must not accept what the
    step-by-step rule refuses (+2 then -2 ticks is a step of 4, more than the tolerance of 2)."""
    raw, counter = stream(400, period=100)
    tb_rate = 100
    jitter = np.random.default_rng(9).integers(-1, 2, 400)  # steps within 2 ticks: consistent
    jitter[[50, 150, 250, 350]], jitter[[51, 151, 251, 351]] = 2, -2  # a step of 4: not, though on the grid +-2
    raw = raw + jitter
    scalar = TimeBase(STF_HZ)
    scalar.set_rate(tb_rate)
    expected = push_all(scalar, raw, counter)
    vector = TimeBase(STF_HZ)
    vector.set_rate(tb_rate)
    parts = [vector.process(raw[a:a + 50], counter[a:a + 50], np.arange(a, min(a + 50, 400))) for a in range(0, 400, 50)]
    assert np.concatenate([p[0] for p in parts]).tolist() == [i for i, _, _ in expected]
    assert np.concatenate([p[1] for p in parts]).tolist() == [t for _, t, _ in expected]
    assert vector.counts == scalar.counts and scalar.counts.inconsistent > 0
