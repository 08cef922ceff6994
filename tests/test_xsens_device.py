"""The emulated MTi on its own, over a pty with plain pyserial: exact bytes against protocols.md's golden
frames, the power-up / reset / WakeUp behaviour, baud-rate state, and the content of its MTData2."""

import os
import time

import numpy as np
import pytest
import serial

from benchctl.clock import VirtualClock
from drivers import xbus
from drivers.xbus import Mid, Xdi
from sim.xsens_device import XsensSerialEmulator, serial_emulator_on_tempdir, xbus_frame

GOLDEN_OUTPUT_CONFIG = bytes.fromhex(
    "fa ff c0 20 10 20 ff ff 10 60 ff ff 40 20 00 64 80 20 00 64 40 10 00 64 80 30 00 64 08 10 00 64 e0 20 ff ff 7b")


def still_source(t):
    n = len(t)
    return np.tile([0.0, 0.0, 9.81], (n, 1)), np.tile([0.1, -0.2, 0.3], (n, 1)), np.full(n, 21.0)


def exchange(port, request: bytes, n_reply: int, timeout_s: float = 2.0) -> bytes:
    port.write(request)
    reply = b""
    end = time.monotonic() + timeout_s
    while len(reply) < n_reply and time.monotonic() < end:
        reply += port.read(n_reply - len(reply))
    return reply


@pytest.fixture
def config_device():
    """An emulated MTi that powers up in Config, answering golden-frame requests; device ID 0x037003F3."""
    emu = XsensSerialEmulator(still_source, VirtualClock(speed=50), device_id=0x037003F3, power_on="config")
    emu.start()
    port = serial.Serial(emu.path, 115200, timeout=0.05)
    yield emu, port
    port.close()
    emu.close()


def test_independent_framing_matches_golden():
    assert xbus_frame(0x01, bytes.fromhex("037003f3")) == bytes.fromhex("fa ff 01 04 03 70 03 f3 93")
    assert xbus_frame(0x42, b"\x04") == bytes.fromhex("fa ff 42 01 04 ba")
    assert xbus_frame(0x36, bytes(300))[:6] == bytes.fromhex("fa ff 36 ff 01 2c")


def test_silent_until_the_host_speaks(config_device):
    emu, port = config_device
    time.sleep(0.1)
    assert port.in_waiting == 0 and emu.frames_sent == 0


def test_golden_requests_get_golden_replies(config_device):
    emu, port = config_device
    assert exchange(port, bytes.fromhex("fa ff 30 00 d1"), 5) == bytes.fromhex("fa ff 31 00 d0")
    assert exchange(port, bytes.fromhex("fa ff 00 00 01"), 9) == bytes.fromhex("fa ff 01 04 03 70 03 f3 93")
    assert exchange(port, bytes.fromhex("fa ff 18 00 e9"), 6) == xbus_frame(0x19, b"\x02")  # 115200
    assert exchange(port, bytes.fromhex("fa ff 18 01 0a de"), 5) == bytes.fromhex("fa ff 19 00 e8")
    # every item of the golden configuration is offered, so the ack echoes it
    ack = exchange(port, GOLDEN_OUTPUT_CONFIG, len(GOLDEN_OUTPUT_CONFIG))
    assert ack == xbus.build_message(Mid.OUTPUT_CONFIGURATION, GOLDEN_OUTPUT_CONFIG[4:-1])
    # a corrupted request is ignored (resync on the next 0xFA), the next one answered
    assert exchange(port, bytes.fromhex("fa ff 00 00 02") + bytes.fromhex("fa ff 30 00 d1"), 5) == \
        bytes.fromhex("fa ff 31 00 d0")


def test_config_messages_in_measurement_get_error_4(config_device):
    emu, port = config_device
    assert exchange(port, bytes.fromhex("fa ff 10 00 f1"), 5) == bytes.fromhex("fa ff 11 00 f0")
    parser, got = xbus.XbusParser(), []
    port.write(bytes.fromhex("fa ff 00 00 01"))
    end = time.monotonic() + 2
    while not any(m.mid == Mid.ERROR for m in got) and time.monotonic() < end:
        got += parser.feed(port.read(4096))
    errors = [m for m in got if m.mid == Mid.ERROR]
    assert errors and errors[0].to_bytes() == bytes.fromhex("fa ff 42 01 04 ba")
    assert any(m.mid == Mid.MT_DATA2 for m in got)


def read_messages(port, seconds):
    parser, got = xbus.XbusParser(), []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        got += parser.feed(port.read(4096))
    return got


def read_until(port, done, timeout_s=5.0):
    parser, got = xbus.XbusParser(), []
    end = time.monotonic() + timeout_s
    while not done(got) and time.monotonic() < end:
        got += parser.feed(port.read(4096))
    return got


def test_reset_sends_wakeup_and_a_timely_wakeup_ack_keeps_config():
    """A device that measures at power-up stays in Config only when WakeUpAck comes within 0.5 s."""
    emu = XsensSerialEmulator(still_source, VirtualClock(speed=1), power_on="measurement")
    emu.start()
    try:
        with serial.Serial(emu.path, 115200, timeout=0.01) as port:
            port.write(xbus.go_to_config())
            read_until(port, lambda got: any(m.mid == Mid.GOTO_CONFIG_ACK for m in got))
            port.write(xbus.reset())
            got = read_until(port, lambda got: len(got) >= 2)
            assert [m.mid for m in got][:2] == [Mid.RESET_ACK, Mid.WAKEUP]
            port.write(xbus.wakeup_ack())
            assert not any(m.mid == Mid.MT_DATA2 for m in read_messages(port, 0.7)) and emu.state == "config"
    finally:
        emu.close()


def test_reset_without_wakeup_ack_starts_measuring_at_the_new_baud_rate():
    clock = VirtualClock(speed=50)
    emu = XsensSerialEmulator(still_source, clock, power_on="measurement", baudrate=115200)
    emu.start()
    try:
        with serial.Serial(emu.path, 115200, timeout=0.05) as port:
            port.write(xbus.go_to_config())
            read_until(port, lambda got: any(m.mid == Mid.GOTO_CONFIG_ACK for m in got))
            port.write(xbus.set_baudrate(460800) + xbus.reset())
            got = read_until(port, lambda got: any(m.mid == Mid.RESET_ACK for m in got))
            assert Mid.SET_BAUDRATE_ACK in [m.mid for m in got] and emu.baudrate == 460800
            # the host still at 115200 now sees no valid frame, only garbled bytes
            assert not read_messages(port, 0.1)
            port.baudrate = 460800
            got = read_until(port, lambda got: sum(m.mid == Mid.MT_DATA2 for m in got) > 10)
            assert sum(m.mid == Mid.MT_DATA2 for m in got) > 10  # no WakeUpAck: measurement
    finally:
        emu.close()


def test_mtdata2_content_delta_v_and_delta_q_are_consistent(config_device):
    emu, port = config_device
    exchange(port, GOLDEN_OUTPUT_CONFIG, len(GOLDEN_OUTPUT_CONFIG))
    port.write(xbus.go_to_measurement())
    frames = read_until(port, lambda got: sum(m.mid == Mid.MT_DATA2 for m in got) > 10)
    frames = [m for m in frames if m.mid == Mid.MT_DATA2]
    assert len(frames) > 10
    decoded = [xbus.decode_mtdata2(m.data) for m in frames]
    dt = 0.01  # 100 Hz
    for d in decoded:
        assert d[Xdi.ACCELERATION] == pytest.approx((0.0, 0.0, 9.81), rel=1e-7)
        assert d[Xdi.DELTA_V] == pytest.approx((0.0, 0.0, 9.81 * dt), rel=1e-7)
        w = np.array([0.1, -0.2, 0.3])
        half = np.linalg.norm(w) * dt / 2
        q = [np.cos(half), *(np.sin(half) * w / np.linalg.norm(w))]
        assert d[Xdi.DELTA_Q] == pytest.approx(q, rel=1e-6, abs=1e-9)
        assert d[Xdi.TEMPERATURE] == (21.0,) and d[Xdi.STATUS_WORD] & xbus.Status.SELF_TEST_OK
    stf = np.array([d[Xdi.SAMPLE_TIME_FINE] for d in decoded])
    counters = np.array([d[Xdi.PACKET_COUNTER] for d in decoded])
    assert np.all(np.diff(stf) == 100) and np.all(np.diff(counters) == 1)


def test_stable_link_follows_a_reconnect():
    emu = serial_emulator_on_tempdir(still_source, VirtualClock(speed=50))
    first = emu.start()
    assert os.readlink(first).startswith("/dev/pts/")
    emu.disconnect()
    assert not os.path.lexists(first)  # unplugged: the link goes, as a by-id link does
    assert emu.reconnect() == first and os.path.exists(first)
    emu.close()
    assert not os.path.lexists(first) and not os.path.exists(os.path.dirname(first))
