"""The vectorised Xbus stream path (drivers.xbus_stream) gives exactly what the general parser gives: the same
frames in the same order, the same values, the same counters, whatever the chunking and whatever is mixed in."""

import random

import numpy as np
import pytest

from drivers import xbus
from drivers.xbus import Mid, Precision, Xdi
from drivers.xbus_stream import FixedLayout, FrameBlock, XbusStreamParser


def driver_layout_frame(k: int, precision: int = Precision.F32, rng=None) -> bytes:
    rng = rng or np.random.default_rng(k)
    packets = [(Xdi.PACKET_COUNTER, k & 0xFFFF), (Xdi.SAMPLE_TIME_FINE, (1000 + 5 * k) & 0xFFFFFFFF),
               (Xdi.ACCELERATION | precision, rng.normal(0, 5, 3)), (Xdi.RATE_OF_TURN | precision, rng.normal(0, 1, 3)),
               (Xdi.TEMPERATURE | precision, 25.0 + rng.normal()), (Xdi.STATUS_WORD, int(rng.integers(1 << 32)))]
    return xbus.build_message(Mid.MT_DATA2, xbus.encode_mtdata2(packets))


def expand(items) -> list:
    """Stream-parser output as (mid, decoded) per frame, FrameBlocks row by row."""
    out = []
    for item in items:
        if isinstance(item, FrameBlock):
            for i in range(item.n):
                out.append((Mid.MT_DATA2, {k: (int(v[i]) if v.ndim == 1 else tuple(v[i].tolist()))
                                           for k, v in item.values.items()}))
        else:
            out.append(_general(item))
    return out


def _general(msg) -> tuple:
    if msg.mid == Mid.MT_DATA2:
        try:
            d = xbus.decode_mtdata2(msg.data)
        except xbus.XbusFormatError:
            return (msg.mid, msg.data)
        return (msg.mid, {k: tuple(float(x) for x in v) if isinstance(v, tuple) else v for k, v in d.items()})
    return (msg.mid, msg.bid, msg.data)


def hostile_stream(rng: random.Random, n_items: int, precision=Precision.F32) -> bytes:
    """Long runs of one layout with everything the general path must handle mixed in."""
    out, k = bytearray(), 0
    nrng = np.random.default_rng(rng.randrange(1 << 30))
    for _ in range(n_items):
        r = rng.random()
        if r < 0.55:
            for _ in range(rng.choice((1, 5, 50, 400))):
                out += driver_layout_frame(k, precision, nrng)
                k += 1
        elif r < 0.65:  # flipped bytes
            frame = bytearray(driver_layout_frame(k, precision, nrng))
            for _ in range(rng.randint(1, 3)):
                frame[rng.randrange(len(frame))] ^= rng.randrange(1, 256)
            out += frame
            k += 1
        elif r < 0.72:  # checksum-valid corruption: +d and -d in two bytes
            frame = bytearray(driver_layout_frame(k, precision, nrng))
            i, j = rng.sample(range(1, len(frame) - 1), 2)
            d = rng.randrange(1, 256)
            frame[i], frame[j] = (frame[i] + d) & 0xFF, (frame[j] - d) & 0xFF
            out += frame
            k += 1
        elif r < 0.8:  # garbage rich in preambles
            out += bytes(0xFA if rng.random() < 0.1 else rng.randrange(256) for _ in range(rng.randint(1, 200)))
        elif r < 0.86:  # truncated frame
            frame = driver_layout_frame(k, precision, nrng)
            out += frame[: rng.randrange(1, len(frame))]
        elif r < 0.93:  # another layout (other precision, an extra packet)
            other = Precision.F64 if precision != Precision.F64 else Precision.F32
            out += driver_layout_frame(k, other, nrng)
            out += xbus.build_message(Mid.MT_DATA2, xbus.encode_mtdata2([(Xdi.PACKET_COUNTER, k), (0x7701, b"abc")]))
        else:  # other messages, a foreign BID
            out += xbus.build_message(rng.choice((Mid.ERROR, Mid.WAKEUP, 0x99)), rng.randbytes(rng.randint(0, 9)),
                                      0xFF if rng.random() < 0.8 else 0x01)
    return bytes(out)


@pytest.mark.parametrize("precision, seed", [(p, 0) for p in Precision] + [(Precision.F32, 1), (Precision.F32, 2)])
def test_stream_parser_equals_the_general_parser(seed, precision):
    rng = random.Random(seed)
    stream = hostile_stream(rng, 120, precision)
    general, fast = xbus.XbusParser({0xFF}, True), XbusStreamParser({0xFF}, True)
    expected, got = [], []
    pos = 0
    while pos < len(stream):
        step = rng.choice((1, 61, 300, 4096, 65536))
        chunk = stream[pos : pos + step]
        expected += [_general(m) for m in general.feed(chunk)]
        got += expand(fast.feed_batches(chunk))
        pos += step
    expected += [_general(m) for m in general.flush()]
    got += [_general(m) for m in fast.flush()]
    assert got == expected
    assert fast.fast_frames > 0.5 * sum(1 for m in expected if m[0] == Mid.MT_DATA2)  # the fast path did the bulk
    for counter in ("frames", "checksum_errors", "header_errors", "discarded_bytes", "pending"):
        assert getattr(fast, counter) == getattr(general, counter), counter


def test_layout_of_the_real_capture_is_general_path_only():
    """The golden real MTData2 (protocols.md 1.5) carries UtcTime: not a plain number, so no fixed layout."""
    from test_xbus import GOLDEN_MTDATA2

    assert FixedLayout.of(GOLDEN_MTDATA2) is None
    parser = XbusStreamParser({0xFF}, True)
    items = parser.feed_batches(GOLDEN_MTDATA2 * 50)
    assert len(items) == 50 and all(isinstance(m, xbus.Message) for m in items) and parser.fast_frames == 0


def test_fixed_point_values_decode_as_the_general_decoder():
    frames = b"".join(driver_layout_frame(k, Precision.FP1632) for k in range(200))
    parser = XbusStreamParser({0xFF}, True)
    items = parser.feed_batches(frames) + parser.feed_batches(frames)
    blocks = [i for i in items if isinstance(i, FrameBlock)]
    assert sum(b.n for b in blocks) >= 200
    block = blocks[-1]
    last = xbus.decode_mtdata2(xbus.XbusParser().feed(frames[-len(driver_layout_frame(199, Precision.FP1632)):])[0].data)
    assert tuple(block.values[Xdi.ACCELERATION][-1]) == last[Xdi.ACCELERATION]  # bit for bit
    assert block.values[Xdi.SAMPLE_TIME_FINE][-1] == last[Xdi.SAMPLE_TIME_FINE]
