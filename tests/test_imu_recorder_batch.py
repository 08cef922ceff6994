"""The recorder takes a driver's SampleBatch with array operations: the same rows, counts and events as taking
the same samples one by one (benchctl/imu_recorder.py: _take_batch against _take)."""

import numpy as np
import pytest

from benchctl.imu_recorder import ImuRecorder
from drivers.base import ImuSample, SampleBatch


class Writer:
    def __init__(self):
        self.parts = []

    def append_imu(self, t, accel, gyro, **extra):
        self.parts.append((np.array(t), np.array(accel), np.array(gyro), {k: np.array(v) for k, v in extra.items()}))

    def rows(self):
        t = np.concatenate([p[0] for p in self.parts])
        cols = [np.concatenate([p[i] for p in self.parts]) for i in (1, 2)]
        extra = {k: np.concatenate([p[3][k] for p in self.parts]) for k in self.parts[0][3]}
        return t, cols, extra


def samples(seed):
    """100 Hz with counter gaps, a stretch without counters (gaps by time), times that go back, no temperature."""
    rng = np.random.default_rng(seed)
    out, k = [], 0
    for i in range(600):
        k += 1 + (rng.random() < 0.03) * int(rng.integers(1, 5))
        t = k / 100
        if rng.random() < 0.01:
            t -= 0.5  # not after the previous: dropped with an event
        no_counter = 200 <= i < 260
        out.append(ImuSample(t, tuple(rng.normal(size=3)), tuple(rng.normal(size=3)),
                             None if i % 7 == 0 else 25.0, None if no_counter else k & 0xFFFF,
                             None if i % 11 == 0 else int(rng.integers(1 << 20))))
    return out


def run(chunks, pause_at=None, resume_from=None):
    writer, events = Writer(), []
    rec = ImuRecorder(None, writer, 100.0, lambda name, **f: events.append((name, f)), time_offset_s=3.0)
    rec.dropped = None
    for j, chunk in enumerate(chunks):
        if pause_at is not None and j == pause_at[0]:
            rec.pause()
        if pause_at is not None and j == pause_at[1]:
            rec.dropped = rec.resume(resume_from)
        if isinstance(chunk, list):
            for s in chunk:
                rec._take(s)
        else:
            rec._take_batch(chunk)
    rec.flush()
    return rec, writer, events


@pytest.mark.parametrize("seed, late", [(0, False), (1, False), (2, False), (0, True), (1, True)])
def test_batches_give_what_single_samples_give(seed, late):
    """late: resume(from_t) names an IMU time inside a later chunk (a lagging host's samples of the pause)."""
    s = samples(seed)
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.choice(np.arange(1, len(s)), 40, replace=False))
    pieces = [s[a:b] for a, b in zip([0, *cuts], [*cuts, len(s)])]
    pause = (10, 14)
    from_t = s[(cuts[15] + cuts[16]) // 2].t + 3.0 if late else None  # recorder time: time_offset_s = 3 s
    one, w1, e1 = run(pieces, pause, from_t)
    many, w2, e2 = run([SampleBatch.of(p) for p in pieces], pause, from_t)
    assert (one.n_samples, one.n_gaps, one.lost_samples, one.dropped, one.latest_t, one.first_t) == \
        (many.n_samples, many.n_gaps, many.lost_samples, many.dropped, many.latest_t, many.first_t)
    assert one.last_sample == many.last_sample
    if late:
        t1 = w1.rows()[0]
        assert not ((t1 >= pieces[pause[1]][0].t + 3.0) & (t1 < from_t)).any()
    assert one.gaps == many.gaps and e1 == e2 and one.n_gaps > 5 and one.dropped > 0
    assert list(one._recent) == list(many._recent) and np.allclose(one._recent_rate, many._recent_rate)
    (t1, c1, x1), (t2, c2, x2) = w1.rows(), w2.rows()
    assert np.array_equal(t1, t2) and all(np.array_equal(a, b) for a, b in zip(c1, c2))
    assert all(np.array_equal(x1[k], x2[k], equal_nan=True) for k in x1)
