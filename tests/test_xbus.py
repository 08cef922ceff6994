"""Xbus codec against the golden frames of protocols.md section 1."""

import pytest

from drivers import xbus
from drivers.base import ProtocolError
from drivers.xbus import Mid, Xdi

GOLDEN = {
    "GoToConfig": (xbus.go_to_config(), "fa ff 30 00 d1"),
    "GoToMeasurement": (xbus.go_to_measurement(), "fa ff 10 00 f1"),
    "ReqDID": (xbus.req_device_id(), "fa ff 00 00 01"),
    "ReqBaudrate": (xbus.req_baudrate(), "fa ff 18 00 e9"),
    "Reset": (xbus.reset(), "fa ff 40 00 c1"),
    "WakeUpAck": (xbus.wakeup_ack(), "fa ff 3f 00 c2"),
    "ReqProductCode": (xbus.req_product_code(), "fa ff 1c 00 e5"),
    "ReqFWRev": (xbus.req_firmware_rev(), "fa ff 12 00 ef"),
    "GoToConfigAck": (xbus.ack(Mid.GOTO_CONFIG), "fa ff 31 00 d0"),
    "GoToMeasurementAck": (xbus.ack(Mid.GOTO_MEASUREMENT), "fa ff 11 00 f0"),
    "SetBaudrateAck": (xbus.ack(Mid.SET_BAUDRATE), "fa ff 19 00 e8"),
    "WakeUp": (xbus.build_message(Mid.WAKEUP), "fa ff 3e 00 c3"),
    "DeviceID": (xbus.build_message(Mid.DEVICE_ID, bytes.fromhex("037003f3")), "fa ff 01 04 03 70 03 f3 93"),
    "Error(0x04)": (xbus.error(xbus.ErrorCode.INVALID_MESSAGE), "fa ff 42 01 04 ba"),
    "SetBaudrate(0x0A)": (xbus.build_message(Mid.SET_BAUDRATE, b"\x0a"), "fa ff 18 01 0a de"),
}

# protocols.md 1.4: PacketCounter, SampleTimeFine @FFFF; Acc, RoT, DeltaV, DeltaQ, Temperature @100; Status @FFFF
GOLDEN_OUTPUT_CONFIG = bytes.fromhex(
    "fa ff c0 20 10 20 ff ff 10 60 ff ff 40 20 00 64 80 20 00 64 40 10 00 64 80 30 00 64 08 10 00 64 e0 20 ff ff 7b"
)

# protocols.md 1.5: real capture, einride testdata/1/messages.golden
GOLDEN_MTDATA2 = bytes.fromhex(
    "fa ff 36 62"
    "10 20 02 a986"
    "10 60 04 0314ed53"
    "10 10 0c 07440be0 07e3 01 14 0d 2f 18 37"
    "e0 20 04 01800007"
    "40 20 0c bc8e5466 c0e82f10 bf9ad29e"
    "40 10 0c b935269f bd949930 bc462346"
    "80 20 0c bb425c34 3b1068df 3ae1c7e5"
    "80 30 10 3f800001 b778c7f0 3738d827 37107fee"
    "f7"
)


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_builders_match_golden_frames(name):
    built, golden = GOLDEN[name]
    assert built == bytes.fromhex(golden)


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_frames_parse_back(name):
    frame = bytes.fromhex(GOLDEN[name][1])
    parser = xbus.XbusParser()
    (msg,) = parser.feed(frame)
    assert msg.to_bytes() == frame and msg.bid == 0xFF
    assert parser.checksum_errors == 0 and parser.discarded_bytes == 0


def test_output_configuration_golden():
    items = [
        (Xdi.PACKET_COUNTER, 0xFFFF), (Xdi.SAMPLE_TIME_FINE, 0xFFFF), (Xdi.ACCELERATION, 100),
        (Xdi.RATE_OF_TURN, 100), (Xdi.DELTA_V, 100), (Xdi.DELTA_Q, 100), (Xdi.TEMPERATURE, 100),
        (Xdi.STATUS_WORD, 0xFFFF),
    ]
    assert xbus.set_output_configuration(items) == GOLDEN_OUTPUT_CONFIG
    (msg,) = xbus.XbusParser().feed(GOLDEN_OUTPUT_CONFIG)
    assert xbus.decode_output_configuration(msg.data) == [(int(x), f) for x, f in items]


def test_real_mtdata2_capture_decodes_to_listed_values():
    parser = xbus.XbusParser()
    (msg,) = parser.feed(GOLDEN_MTDATA2)
    assert msg.mid == Mid.MT_DATA2 and len(msg.data) == 98
    d = xbus.decode_mtdata2(msg.data)
    assert d[Xdi.PACKET_COUNTER] == 43398
    assert d[Xdi.SAMPLE_TIME_FINE] == 51703123
    assert d[Xdi.UTC_TIME] == xbus.UtcTime(121900000, 2019, 1, 20, 13, 47, 24, 0x37)
    status = d[Xdi.STATUS_WORD]
    assert status & xbus.Status.SELF_TEST_OK and status & xbus.Status.ORIENTATION_VALID
    assert status & xbus.Status.GPS_VALID and (status >> 23) & 0x7 == 3  # FilterMode 3
    assert not xbus.is_clipped(status)
    # the listed values have 5-6 significant digits
    assert d[Xdi.ACCELERATION] == pytest.approx((-0.017374, -7.255745, -1.209553), abs=1e-6)
    assert d[Xdi.DELTA_V] == pytest.approx((-0.000173, -0.072558, -0.012093), abs=1e-6)
    assert d[Xdi.RATE_OF_TURN] == pytest.approx((-0.0029657, 0.0022035, 0.0017226), abs=1e-7)
    assert d[Xdi.DELTA_Q] == pytest.approx((1.0000001, -1.48285e-5, 1.10176e-5, 8.61285e-6), rel=1e-5)


def test_fixed_point_examples():
    assert xbus.encode_floats([-1.5], xbus.Precision.FP1220) == bytes.fromhex("ffe80000")
    assert xbus.encode_floats([-1.5], xbus.Precision.FP1632) == bytes.fromhex("80000000fffe")
    assert xbus.decode_floats(bytes.fromhex("ffe80000"), xbus.Precision.FP1220) == (-1.5,)
    assert xbus.decode_floats(bytes.fromhex("80000000fffe"), xbus.Precision.FP1632) == (-1.5,)


def test_every_number_format_is_honoured_per_packet():
    acc = (1.25, -9.8125, 0.5)
    for precision in xbus.Precision:
        payload = xbus.encode_mtdata2([(Xdi.ACCELERATION | precision, acc), (Xdi.TEMPERATURE | precision, 21.5)])
        d = xbus.decode_mtdata2(payload)
        assert d[Xdi.ACCELERATION] == acc and d[Xdi.TEMPERATURE] == (21.5,)
        assert payload[2] == 3 * xbus.PRECISION_BYTES[precision]


def test_unknown_xdis_are_skipped_by_size_in_any_order():
    payload = (
        bytes.fromhex("7777 05 0102030405")  # unknown XDI, 5 bytes
        + xbus.encode_mtdata2([(Xdi.RATE_OF_TURN, (0.5, 0.25, -1.0))])
        + bytes.fromhex("a010 00")  # unknown, empty
        + xbus.encode_mtdata2([(Xdi.PACKET_COUNTER, 7)])
    )
    d = xbus.decode_mtdata2(payload)
    assert d[Xdi.RATE_OF_TURN] == (0.5, 0.25, -1.0) and d[Xdi.PACKET_COUNTER] == 7
    assert d[0x7777] == bytes([1, 2, 3, 4, 5]) and d[0xA010] == b""


@pytest.mark.parametrize(
    "payload, words",
    [
        (bytes.fromhex("1020"), "header truncated"),
        (bytes.fromhex("1020 04 00"), "says 4 bytes"),
        (bytes.fromhex("4020 08 0000000000000000"), "expected 12"),
        (bytes.fromhex("1020 04 00000000"), "expected 2"),
    ],
)
def test_malformed_mtdata2_raises_protocol_error(payload, words):
    with pytest.raises(ProtocolError, match=words):
        xbus.decode_mtdata2(payload)


def test_extended_length_frame_is_big_endian():
    data = bytes(range(256)) * 2  # 512 bytes
    frame = xbus.build_message(Mid.MT_DATA2, data)
    assert frame[:6] == bytes.fromhex("fa ff 36 ff 02 00") and len(frame) == 6 + 512 + 1
    assert sum(frame[1:]) & 0xFF == 0
    (msg,) = xbus.XbusParser().feed(frame)
    assert msg.data == data
    with pytest.raises(xbus.XbusFormatError):
        xbus.build_message(Mid.MT_DATA2, bytes(2049))


def test_mtdata2_of_300_bytes_is_307_bytes_on_the_wire():
    frame = xbus.build_message(Mid.MT_DATA2, bytes(300))
    assert len(frame) == 307 and frame[:6] == bytes.fromhex("fa ff 36 ff 01 2c")


def test_byte_by_byte_feeding_and_resync_after_garbage():
    frames = [xbus.go_to_config(), xbus.build_message(Mid.DEVICE_ID, b"\x03\x70\x03\xf3"), xbus.error(4)]
    corrupted = bytearray(xbus.build_message(Mid.MT_DATA2, bytes(40)))
    corrupted[10] ^= 0x55
    # the leading garbage claims a 250-byte frame: its frames come out once that candidate fails
    stream = b"\x00\xfa\xfa\x13" + frames[0] + bytes(corrupted) + frames[1] + b"\xfa\xff" + frames[2] + bytes(300)
    parser = xbus.XbusParser()
    out = []
    for b in stream:
        out += parser.feed(bytes([b]))
    assert [m.to_bytes() for m in out] == frames
    assert parser.checksum_errors >= 1
    accepted = sum(len(f) for f in frames)
    assert parser.discarded_bytes + accepted + parser.pending == len(stream)


def test_frame_starting_inside_a_corrupted_frame_is_recovered():
    inner = xbus.build_message(Mid.GOTO_CONFIG_ACK)
    # a header claiming 40 bytes whose body holds a complete valid frame, then a bad checksum
    outer = bytes.fromhex("fa ff 36 28") + bytes(10) + inner + bytes(40 - 10 - len(inner)) + b"\x00"
    assert sum(outer[1:]) & 0xFF != 0
    out = xbus.XbusParser().feed(outer + xbus.go_to_config())
    assert [m.to_bytes() for m in out] == [inner, xbus.go_to_config()]


def test_impossible_extended_length_is_rejected_without_waiting():
    parser = xbus.XbusParser()
    out = parser.feed(bytes.fromhex("fa ff 36 ff 7f ff") + xbus.go_to_config())
    assert [m.mid for m in out] == [Mid.GOTO_CONFIG] and parser.header_errors == 1


def test_error_names_and_info_payloads():
    assert xbus.error_code_name(4) == "InvalidMessage (4)"
    assert xbus.error_code_name(99) == "unknown error (99)"
    assert xbus.decode_device_id(bytes.fromhex("037003f3")) == 0x037003F3
    assert xbus.decode_product_code(b"MTi-630-8A1G6\0\0\0") == "MTi-630-8A1G6"
    assert xbus.decode_firmware(bytes([1, 12, 3])) == "1.12.3"
    assert xbus.set_baudrate(921600) == xbus.build_message(Mid.SET_BAUDRATE, b"\x80")
    assert xbus.BAUD_CODE_TO_RATE[0x0A] == xbus.BAUD_CODE_TO_RATE[0x80] == 921600
    with pytest.raises(xbus.XbusFormatError, match="no Xbus baud code for 12345"):
        xbus.set_baudrate(12345)


def test_clipping_flags():
    assert xbus.is_clipped(int(xbus.Status.CLIP_GYR_Z | xbus.Status.SELF_TEST_OK))
    assert not xbus.is_clipped(int(xbus.Status.SELF_TEST_OK)) and not xbus.is_clipped(None)


def test_bid_filter_rejects_foreign_bus_ids():
    foreign = xbus.build_message(Mid.GOTO_CONFIG_ACK, bid=0x01)
    parser = xbus.XbusParser(bids={0xFF})
    out = parser.feed(foreign + xbus.go_to_config())
    assert [m.mid for m in out] == [Mid.GOTO_CONFIG] and parser.header_errors == 1
    assert parser.discarded_bytes == len(foreign)
    assert xbus.XbusParser().feed(foreign)[0].bid == 0x01


def test_one_corrupted_frame_counts_one_checksum_error():
    # a payload full of preambles: candidates inside the bad frame are not counted again
    bad = bytearray(xbus.build_message(Mid.MT_DATA2, b"\xfa\x01" * 30))
    bad[5] ^= 0x01
    parser = xbus.XbusParser()
    out = parser.feed(bytes(bad) + bytes(bad) + xbus.go_to_config() + bytes(300))
    assert [m.mid for m in out] == [Mid.GOTO_CONFIG]
    assert parser.checksum_errors == 2


def test_flush_releases_a_frame_held_behind_an_incomplete_candidate():
    parser = xbus.XbusParser()
    # garbage preamble claiming 250 bytes, then an ack; on an idle line the ack must not wait for 250 bytes
    assert parser.feed(b"\xfa\xff\x36\xfa" + xbus.ack(Mid.GOTO_CONFIG)) == []
    assert [m.mid for m in parser.flush()] == [Mid.GOTO_CONFIG_ACK]
    assert parser.pending == 0 and parser.discarded_bytes == 4
