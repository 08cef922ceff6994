"""Baud-rate switching (issue 13 item 1): golden SetBaudrate frames (protocols.md 1.1/1.3), the emulated MTi's baud
state, and the serial driver finding, switching, confirming and falling back on its own."""

import numpy as np
import pytest
import serial

from benchctl.clock import VirtualClock
from benchctl.station import build_station, simulated_station_config
from drivers import xbus
from drivers.base import DeviceError, DriverError
from drivers.xbus import Mid
from drivers.xsens_serial import XsensSerialImu
from sim.xsens_device import XsensSerialEmulator
from test_xsens_device import exchange, read_until, still_source
from test_xsens_serial import smooth_source

# SetBaudrate with each code of xsbaudcode.h: FA FF 18 01 code CS, CS = -(FF + 18 + 01 + code) & FF
GOLDEN_SET_BAUDRATE = {
    460800: "fa ff 18 01 00 e8", 230400: "fa ff 18 01 01 e7", 115200: "fa ff 18 01 02 e6",
    57600: "fa ff 18 01 04 e4", 38400: "fa ff 18 01 05 e3", 19200: "fa ff 18 01 07 e1", 9600: "fa ff 18 01 09 df",
    4800: "fa ff 18 01 0b dd", 2000000: "fa ff 18 01 0c dc", 4000000: "fa ff 18 01 0d db",
    3500000: "fa ff 18 01 0e da", 921600: "fa ff 18 01 80 68",  # 921600 as 0x80 (xsbaud.c XsBaud_rateToCode)
}
GOLDEN_OTHER = {
    "SetBaudrate(0x0A) (921600, newer firmware)": (xbus.build_message(Mid.SET_BAUDRATE, b"\x0a"), "fa ff 18 01 0a de"),
    "ReqBaudrate": (xbus.req_baudrate(), "fa ff 18 00 e9"),
    "ReqBaudrate ack, 115200": (xbus.ack(Mid.SET_BAUDRATE, b"\x02"), "fa ff 19 01 02 e5"),
    "SetBaudrate ack": (xbus.ack(Mid.SET_BAUDRATE), "fa ff 19 00 e8"),
    "Reset": (xbus.reset(), "fa ff 40 00 c1"),
    "ResetAck": (xbus.ack(Mid.RESET), "fa ff 41 00 c0"),
    "WakeUp": (xbus.build_message(Mid.WAKEUP), "fa ff 3e 00 c3"),
    "WakeUpAck": (xbus.wakeup_ack(), "fa ff 3f 00 c2"),
    "ReqOutputConfiguration": (xbus.req_output_configuration(), "fa ff c0 00 41"),
}


@pytest.mark.parametrize("rate", sorted(GOLDEN_SET_BAUDRATE))
def test_set_baudrate_builder_matches_golden_and_decodes_back(rate):
    frame = bytes.fromhex(GOLDEN_SET_BAUDRATE[rate])
    assert xbus.set_baudrate(rate) == frame
    (msg,) = xbus.XbusParser().feed(frame)
    assert xbus.BAUD_CODE_TO_RATE[msg.data[0]] == rate


@pytest.mark.parametrize("name", sorted(GOLDEN_OTHER))
def test_other_baud_and_reset_messages_match_golden(name):
    built, golden = GOLDEN_OTHER[name]
    assert built == bytes.fromhex(golden)


def test_unknown_baud_rate_has_no_code():
    with pytest.raises(xbus.XbusFormatError, match="no Xbus baud code for 1000000"):
        xbus.set_baudrate(1_000_000)


# ----------------------------------------------------------------------------------------------- emulator
@pytest.mark.parametrize("code, rate", [(0x0C, 2000000), (0x0A, 921600), (0x80, 921600), (0x09, 9600)])
def test_emulator_stores_the_rate_and_takes_it_at_reset(code, rate):
    clock = VirtualClock(speed=1)
    emu = XsensSerialEmulator(still_source, clock, power_on="config", baudrate=115200)
    emu.start()
    try:
        with serial.Serial(emu.path, 115200, timeout=0.05) as port:
            assert exchange(port, xbus.go_to_config(), 5) == bytes.fromhex("fa ff 31 00 d0")
            assert exchange(port, xbus.build_message(Mid.SET_BAUDRATE, bytes((code,))), 5) == \
                bytes.fromhex("fa ff 19 00 e8")  # acknowledged at the old rate ...
            assert emu.baudrate == 115200  # ... and stored, not yet applied
            assert exchange(port, xbus.reset(), 5) == bytes.fromhex("fa ff 41 00 c0")
            port.baudrate = rate  # the host follows; the WakeUp comes at the new rate after the boot
            got = read_until(port, lambda got: any(m.mid == Mid.WAKEUP for m in got), timeout_s=2.0)
            assert [m.mid for m in got] == [Mid.WAKEUP] and emu.baudrate == rate
            port.write(xbus.wakeup_ack())
            reply = exchange(port, xbus.req_baudrate(), 6)
            assert xbus.BAUD_CODE_TO_RATE[reply[4]] == rate and emu.state == "config"
    finally:
        emu.close()


def test_emulator_refuses_a_rate_above_its_maximum():
    emu = XsensSerialEmulator(still_source, VirtualClock(speed=50), power_on="config", max_baudrate=921600)
    emu.start()
    try:
        with serial.Serial(emu.path, 115200, timeout=0.05) as port:
            exchange(port, xbus.go_to_config(), 5)
            assert exchange(port, xbus.set_baudrate(2_000_000), 6) == xbus.error(xbus.ErrorCode.BAUDRATE_INVALID)
    finally:
        emu.close()


# ----------------------------------------------------------------------------------------------- driver
@pytest.fixture
def clock():
    return VirtualClock(speed=50)


def emulator(clock, **kw):
    emu = XsensSerialEmulator(smooth_source, clock, **kw)
    emu.start()
    return emu


def driver(emu, clock, **kw):
    kw.setdefault("timeout_s", 5.0)
    kw.setdefault("min_wall_timeout_s", 1.0)
    return XsensSerialImu(emu.path, clock=clock, **kw)


def test_rate_alone_switches_the_baud_rate_and_streams_2_khz(clock):
    """Found at 115200 (as shipped); 2 kHz of 61-byte frames needs 1 220 000 baud: 2 000 000 is the lowest
    Xbus rate that carries it. The exact bytes sent are the golden ones."""
    emu = emulator(clock, baudrate=115200)
    try:
        with driver(emu, clock) as imu:
            assert imu.baudrate == 115200 and imu.device_info().serial == "03700001"
            imu.configure(2000)
            assert imu.baudrate == emu.baudrate == 2_000_000 and emu.baudrate_history[-1] == 2_000_000
            sent = emu.frames_received
            k = sent.index(bytes.fromhex(GOLDEN_SET_BAUDRATE[2_000_000]))
            assert sent[k + 1] == bytes.fromhex("fa ff 40 00 c1")  # Reset right after
            assert bytes.fromhex("fa ff 18 00 e9") in sent[k + 2:]  # ReqBaudrate: confirmed at the new rate
            events = imu.take_events()
            assert [e["baudrate"] for e in events if e["event"] == "imu_baudrate"] == [2_000_000]
            imu.start()
            samples = [imu.read() for _ in range(4000)]
        ticks = np.array([round(s.t * 1e4) for s in samples])
        assert np.all(np.diff(ticks) == 5) and imu.stats.lost_samples == 0 and imu.stats.checksum_errors == 0
    finally:
        emu.close()


def test_a_device_that_does_not_take_the_rate_is_found_at_the_old_one_and_said_so(clock):
    emu = emulator(clock, baudrate=115200, ignores_baudrate_change=True)
    try:
        with driver(emu, clock, config_attempts=1) as imu:
            with pytest.raises(DriverError, match="did not answer at 460800 and still answers at 115200"):
                imu.configure(400)
            assert imu.baudrate == 115200
            assert any(e["event"] == "imu_baudrate_fallback" for e in imu.take_events())
            imu.configure(100)  # the device is usable where it is
            imu.start()
            assert len([imu.read() for _ in range(50)]) == 50
    finally:
        emu.close()


def test_a_rate_the_device_refuses_is_named(clock):
    emu = emulator(clock, baudrate=115200, max_baudrate=921600)
    try:
        with driver(emu, clock) as imu:
            with pytest.raises(DeviceError, match=r"SetBaudrate\(2000000\) with Error BaudrateInvalid"):
                imu.configure(2000)
    finally:
        emu.close()


def test_the_rate_is_found_at_open_where_an_earlier_run_left_it(clock):
    emu = emulator(clock, baudrate=921600)
    try:
        with driver(emu, clock) as imu:
            assert imu.baudrate == 921600
            assert [e["baudrate"] for e in imu.take_events() if e["event"] == "imu_baudrate_found"] == [921600]
            imu.configure(400)  # 921600 carries 400 Hz: no switch
            assert emu.baudrate_history == [921600]
    finally:
        emu.close()


def test_the_simulated_station_runs_at_the_procedure_rate():
    station = build_station(simulated_station_config(seed=1), {}, sample_rate_hz=400.0)
    with station:
        imu = station.imu
        imu.open()
        imu.configure(400)
        imu.start()
        samples = [imu.read() for _ in range(2000)]
        assert station.imu_emulator.baudrate == 460800
    assert np.all(np.diff([round(s.t * 1e4) for s in samples]) == 25)
