"""The emulated SLCAN adapter: exact lines, and python-can's own `slcan` interface through it on a pty."""

import time
import uuid

import can
import pytest

from sim.slcan_adapter import SlcanAdapter, frame_to_line, line_to_frame


def test_lines_match_the_lawicel_format():
    msg = can.Message(arbitration_id=0x00D, is_extended_id=False, data=bytes.fromhex("0000803f00000000"))
    assert frame_to_line(msg) == b"t00D80000803F00000000\r"
    rtr = can.Message(arbitration_id=0x009, is_extended_id=False, is_remote_frame=True, dlc=8)
    assert frame_to_line(rtr) == b"r0098\r"
    ext = can.Message(arbitration_id=0x18FF0102, is_extended_id=True, data=b"\x01\x02")
    assert frame_to_line(ext) == b"T18FF010220102\r"
    back = line_to_frame("T18FF010220102")
    assert (back.arbitration_id, back.is_extended_id, bytes(back.data)) == (0x18FF0102, True, b"\x01\x02")
    with pytest.raises(ValueError, match="DLC 8 needs 16 hex digits"):
        line_to_frame("t00D800")


@pytest.fixture
def bridged():
    channel = uuid.uuid4().hex
    far = can.Bus(interface="virtual", channel=channel)  # stands for the device behind the adapter
    adapter = SlcanAdapter(can.Bus(interface="virtual", channel=channel)).start()
    host = can.Bus(interface="slcan", channel=adapter.port, sleep_after_open=0, bitrate=500_000)
    yield adapter, host, far
    host.shutdown()
    adapter.close()
    adapter.bus.shutdown()
    far.shutdown()


def test_python_can_slcan_talks_through_the_adapter(bridged):
    adapter, host, far = bridged
    assert host.get_version(1.0) == (10, 13)  # answered after C, S6, O: those lines are processed
    assert adapter.is_open and adapter.bitrate == 500_000
    host.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\xde\xad"))
    got = far.recv(1.0)
    assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (0x123, b"\xde\xad", False)
    host.send(can.Message(arbitration_id=0x009, is_extended_id=False, is_remote_frame=True, dlc=8))
    got = far.recv(1.0)
    assert got.is_remote_frame and got.dlc == 8
    far.send(can.Message(arbitration_id=0x1ABCDE01, is_extended_id=True, data=bytes(range(8))))
    got = host.recv(1.0)
    while got is not None and got.arbitration_id != 0x1ABCDE01:
        got = host.recv(1.0)
    assert got is not None and bytes(got.data) == bytes(range(8)) and got.is_extended_id


def test_closed_adapter_refuses_frames_and_forwards_nothing(bridged):
    adapter, host, far = bridged
    host.close()  # 'C'
    time.sleep(0.1)
    assert not adapter.is_open
    host.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=b"\x01"))
    far.send(can.Message(arbitration_id=0x200, is_extended_id=False, data=b"\x02"))
    assert far.recv(0.2) is None
    assert host.recv(0.2) is None
