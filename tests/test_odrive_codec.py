"""ODrive CAN Simple frames: driver codec and emulated drive against the golden frames of protocols.md 5."""

import struct
import time
import uuid

import can
import pytest

from drivers import odrive_can as od
from sim.odrive_device import EmulatedODrive


def test_arbitration_id_is_node_shifted_by_five_or_cmd():
    assert od.arbitration_id(1, 0x0C) == 0x2C
    assert od.arbitration_id(0, od.CMD_SET_INPUT_VEL) == 0x00D
    assert od.split_id(0x02D) == (1, 0x0D)
    with pytest.raises(ValueError, match="0..63"):
        od.arbitration_id(64, 1)


def test_command_payloads_match_golden_frames():
    assert od.encode_clear_errors() == bytes.fromhex("00")
    assert od.encode_set_controller_mode(od.CONTROL_MODE_VELOCITY, od.INPUT_MODE_VEL_RAMP) == \
        bytes.fromhex("0200000002000000")
    assert od.encode_set_axis_state(od.AXIS_STATE_CLOSED_LOOP_CONTROL)[:4] == bytes.fromhex("08000000")
    assert od.encode_set_axis_state(od.AXIS_STATE_IDLE)[:4] == bytes.fromhex("01000000")
    assert od.encode_set_input_vel(1.0) == bytes.fromhex("0000803f00000000")
    # crate cross-check: node 1 Set_Input_Vel(-2.5, 0.25) -> 0x02D 00 00 20 c0 00 00 80 3e
    assert od.arbitration_id(1, od.CMD_SET_INPUT_VEL) == 0x02D
    assert od.encode_set_input_vel(-2.5, 0.25) == bytes.fromhex("000020c00000803e")


def test_feedback_decoding_matches_golden_frames():
    hb = od.decode_heartbeat(bytes.fromhex("0000000008000000"))
    assert (hb.axis_error, hb.axis_state, hb.procedure_result, hb.trajectory_done) == (0, 8, 0, False)
    assert od.decode_encoder_estimates(bytes.fromhex("000048410000803f")) == (12.5, 1.0)
    with pytest.raises(ValueError, match="8 data bytes"):
        od.decode_encoder_estimates(b"\x00\x00")


def test_error_names_decode_bits_and_keep_unknown_ones():
    assert od.error_names(0x1000 | 0x01000000) == "CURRENT_LIMIT_VIOLATION|WATCHDOG_TIMER_EXPIRED"
    assert od.error_names(0x80) == "0x00000080"
    assert od.error_names(0) == "none"


def _recv_id(bus, arb_id, timeout=1.0):
    while True:
        msg = bus.recv(timeout)
        assert msg is not None, f"no frame 0x{arb_id:03x}"
        if msg.arbitration_id == arb_id and not msg.is_remote_frame:
            return msg


def test_emulated_drive_speaks_the_golden_sequence():
    """Host side written by hand from the golden sequence (not with the driver): the emulator must answer it."""
    ch = uuid.uuid4().hex
    dev_bus, host = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    with EmulatedODrive(dev_bus, node=0, heartbeat_period_s=0.02, encoder_period_s=0, vel_ramp_rate_rev_s2=100):
        send = lambda i, hexdata: host.send(can.Message(arbitration_id=i, is_extended_id=False,
                                                        data=bytes.fromhex(hexdata)))
        send(0x018, "00")
        send(0x00B, "0200000002000000")
        send(0x007, "08000000")  # 4-byte form of the official examples
        _recv_id(host, 0x001)  # drain one that may predate the command
        assert _recv_id(host, 0x001).data == bytes.fromhex("0000000008000000")
        send(0x00D, "0000803f00000000")  # 1.0 rev/s, reached after 10 ms at 100 rev/s^2
        time.sleep(0.05)
        host.send(can.Message(arbitration_id=0x009, is_extended_id=False, is_remote_frame=True, dlc=8))
        pos, vel = struct.unpack("<ff", _recv_id(host, 0x009).data)
        assert vel == 1.0 and pos > 0
        send(0x007, "0100000000000000")
        _recv_id(host, 0x001)
        assert _recv_id(host, 0x001).data[4] == 1  # IDLE
        host.send(can.Message(arbitration_id=0x002, is_extended_id=False, data=b""))  # Estop, DLC 0
        _recv_id(host, 0x001)
        hb = _recv_id(host, 0x001).data
        assert struct.unpack_from("<I", hb)[0] == 0x02000000  # ESTOP_REQUESTED latched
        send(0x007, "08000000")
        _recv_id(host, 0x001)
        assert _recv_id(host, 0x001).data[4] == 1  # refuses closed loop until Clear_Errors
    dev_bus.shutdown(), host.shutdown()
