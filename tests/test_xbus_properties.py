"""Property tests (hypothesis): encode/decode round trips for every number format, frames in any chunking.
Deadlines are off: example timings on a loaded machine are not what these tests check."""

import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import xbus
from drivers.xbus import Precision, Xdi

F32 = st.floats(width=32, allow_nan=False)
F64 = st.floats(allow_nan=False)
FP1220_EXACT = st.integers(-(1 << 31), (1 << 31) - 1).map(lambda k: k / (1 << 20))
FP1632_EXACT = st.integers(-(1 << 47), (1 << 47) - 1).map(lambda k: k / (1 << 32))
FP1220_ANY = st.floats(-2048.0, 2047.999999)
FP1632_ANY = st.floats(-32768.0, 32767.9999999)


@settings(deadline=None)
@given(st.lists(F32, min_size=1, max_size=4))
def test_f32_round_trip_is_exact(values):
    assert xbus.decode_floats(xbus.encode_floats(values, Precision.F32), Precision.F32) == tuple(values)


@settings(deadline=None)
@given(st.lists(F64, min_size=1, max_size=4))
def test_f64_round_trip_is_exact(values):
    assert xbus.decode_floats(xbus.encode_floats(values, Precision.F64), Precision.F64) == tuple(values)


@settings(deadline=None)
@given(st.lists(FP1220_EXACT, min_size=1, max_size=4))
def test_fp1220_round_trip_is_exact_on_its_grid(values):
    data = xbus.encode_floats(values, Precision.FP1220)
    assert len(data) == 4 * len(values)
    assert xbus.decode_floats(data, Precision.FP1220) == tuple(values)


@settings(deadline=None)
@given(st.lists(FP1632_EXACT, min_size=1, max_size=4))
def test_fp1632_round_trip_is_exact_on_its_grid(values):
    data = xbus.encode_floats(values, Precision.FP1632)
    assert len(data) == 6 * len(values)
    assert xbus.decode_floats(data, Precision.FP1632) == tuple(values)


@settings(deadline=None)
@given(FP1220_ANY)
def test_fp1220_rounds_to_half_a_step(x):
    (y,) = xbus.decode_floats(xbus.encode_floats([x], Precision.FP1220), Precision.FP1220)
    assert abs(y - x) <= 2.0**-21


@settings(deadline=None)
@given(FP1632_ANY)
def test_fp1632_rounds_to_half_a_step(x):
    (y,) = xbus.decode_floats(xbus.encode_floats([x], Precision.FP1632), Precision.FP1632)
    assert abs(y - x) <= 2.0**-33


@settings(deadline=None)
@given(st.integers(-(1 << 47), (1 << 47) - 1))
def test_fp1632_wire_layout_is_fraction_then_integer(k):
    data = xbus.encode_floats([k / (1 << 32)], Precision.FP1632)
    frac, integer = struct.unpack(">Ih", data)
    assert (integer << 32) | frac == k


@pytest.mark.parametrize("precision, x", [(Precision.FP1220, 2048.0), (Precision.FP1220, -2048.001),
                                          (Precision.FP1632, 32768.0), (Precision.FP1632, math.nan),
                                          (Precision.F32, 1e39)])
def test_out_of_range_values_raise(precision, x):
    with pytest.raises(xbus.XbusFormatError):
        xbus.encode_floats([x], precision)


_FLOAT_TYPES = sorted(xbus.FLOAT_XDI_COUNT)
_RANGE = {Precision.F32: 2.0**100, Precision.FP1220: 2047.0, Precision.FP1632: 32767.0, Precision.F64: 1e300}


@st.composite
def mtdata2_packets(draw):
    """A random set of distinct float and integer packets, each float one in its own number format."""
    packets = []
    for key in draw(st.lists(st.sampled_from(_FLOAT_TYPES), unique=True, max_size=6)):
        p = draw(st.sampled_from(list(Precision)))
        vals = draw(st.lists(st.floats(-_RANGE[p], _RANGE[p], width=32 if p == Precision.F32 else 64),
                             min_size=xbus.FLOAT_XDI_COUNT[key], max_size=xbus.FLOAT_XDI_COUNT[key]))
        packets.append((key | p, tuple(vals)))
    if draw(st.booleans()):
        packets.append((Xdi.PACKET_COUNTER, draw(st.integers(0, 0xFFFF))))
    if draw(st.booleans()):
        packets.append((Xdi.SAMPLE_TIME_FINE, draw(st.integers(0, 0xFFFFFFFF))))
    if draw(st.booleans()):
        packets.append((Xdi.STATUS_WORD, draw(st.integers(0, 0xFFFFFFFF))))
    return draw(st.permutations(packets))


@settings(deadline=None)
@given(mtdata2_packets())
def test_mtdata2_round_trip_all_formats(packets):
    decoded = xbus.decode_mtdata2(xbus.encode_mtdata2(packets))
    assert len(decoded) == len(packets)
    for xdi, value in packets:
        got = decoded[xdi & xbus.XDI_TYPE_MASK]
        if isinstance(value, int):
            assert got == value
            continue
        p = xdi & 3
        half_step = {Precision.FP1220: 2.0**-21, Precision.FP1632: 2.0**-33}.get(p, 0.0)
        for g, v in zip(got, value, strict=True):
            assert abs(g - v) <= half_step


@given(mid=st.integers(0, 255), bid=st.integers(0, 255), data=st.binary(max_size=2048),
       cuts=st.lists(st.integers(1, 64), max_size=50))
@settings(max_examples=200, deadline=None)
def test_frame_round_trip_in_any_chunking(mid, bid, data, cuts):
    frame = xbus.build_message(mid, data, bid)
    parser = xbus.XbusParser()
    out, pos = [], 0
    for c in cuts:
        out += parser.feed(frame[pos : pos + c])
        pos += c
    out += parser.feed(frame[pos:])
    # a frame could only be preceded by garbage here if it started earlier; it starts at byte 0
    assert out == [xbus.Message(mid, data, bid)]
    assert parser.pending == 0 and parser.discarded_bytes == 0


@given(st.lists(mtdata2_packets(), min_size=1, max_size=5), st.lists(st.integers(0, 7), max_size=30))
@settings(suppress_health_check=[HealthCheck.too_slow], deadline=None)
def test_cached_decoder_equals_the_general_decoder(layouts, order):
    """Mtdata2Decoder remembers a layout per payload length; any sequence of payloads, repeated or not, with
    equal lengths or not, decodes exactly as decode_mtdata2 does."""
    payloads = [xbus.encode_mtdata2(p) for p in layouts]
    decoder = xbus.Mtdata2Decoder()
    for k in list(range(len(payloads))) + order:
        payload = payloads[k % len(payloads)]
        assert decoder(payload) == xbus.decode_mtdata2(payload)


def test_cached_decoder_tells_equal_length_layouts_apart():
    a = xbus.encode_mtdata2([(Xdi.ACCELERATION, (1.0, 2.0, 3.0)), (Xdi.PACKET_COUNTER, 5)])
    b = xbus.encode_mtdata2([(Xdi.RATE_OF_TURN, (1.0, 2.0, 3.0)), (Xdi.PACKET_COUNTER, 5)])
    assert len(a) == len(b)
    decoder = xbus.Mtdata2Decoder()
    assert decoder(a) == decoder(a) == {Xdi.ACCELERATION: (1.0, 2.0, 3.0), Xdi.PACKET_COUNTER: 5}
    assert decoder(b) == {Xdi.RATE_OF_TURN: (1.0, 2.0, 3.0), Xdi.PACKET_COUNTER: 5}
