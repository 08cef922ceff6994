"""ODrive firmware identification (Get_Version, else the heartbeat layout): 0.6.x and 0.5.x supported, anything
else refused by name before a command that moves; every 0.6.11 error, state and procedure result named."""

import math
import time
import uuid

import can
import pytest

from drivers import odrive_can as od
from drivers.base import DriverError, TableFault
from drivers.odrive_can import ODriveCanTable
from sim.odrive_device import VEL_RAMP_RATE_ENDPOINT, EmulatedODrive

# odrive 0.6.11 (PyPI) odrive/enums.py: ODriveError, AxisState, ProcedureResult
ODRIVE_0611_ERRORS = {
    0x1: "INITIALIZING", 0x2: "SYSTEM_LEVEL", 0x4: "TIMING_ERROR", 0x8: "MISSING_ESTIMATE", 0x10: "BAD_CONFIG",
    0x20: "DRV_FAULT", 0x40: "MISSING_INPUT", 0x100: "DC_BUS_OVER_VOLTAGE", 0x200: "DC_BUS_UNDER_VOLTAGE",
    0x400: "DC_BUS_OVER_CURRENT", 0x800: "DC_BUS_OVER_REGEN_CURRENT", 0x1000: "CURRENT_LIMIT_VIOLATION",
    0x2000: "MOTOR_OVER_TEMP", 0x4000: "INVERTER_OVER_TEMP", 0x8000: "VELOCITY_LIMIT_VIOLATION",
    0x10000: "POSITION_LIMIT_VIOLATION", 0x20000: "REQUESTED_CURRENT_TOO_HIGH", 0x1000000: "WATCHDOG_TIMER_EXPIRED",
    0x2000000: "ESTOP_REQUESTED", 0x4000000: "SPINOUT_DETECTED", 0x8000000: "BRAKE_RESISTOR_DISARMED",
    0x10000000: "THERMISTOR_DISCONNECTED", 0x40000000: "CALIBRATION_ERROR"}
ODRIVE_0611_STATES = [(0, "UNDEFINED"), (1, "IDLE"), (2, "STARTUP_SEQUENCE"), (3, "FULL_CALIBRATION_SEQUENCE"),
                      (4, "MOTOR_CALIBRATION"), (6, "ENCODER_INDEX_SEARCH"), (7, "ENCODER_OFFSET_CALIBRATION"),
                      (8, "CLOSED_LOOP_CONTROL"), (9, "LOCKIN_SPIN"), (10, "ENCODER_DIR_FIND"), (11, "HOMING"),
                      (12, "ENCODER_HALL_POLARITY_CALIBRATION"), (13, "ENCODER_HALL_PHASE_CALIBRATION"),
                      (14, "ANTICOGGING_CALIBRATION"), (15, "HARMONIC_CALIBRATION"),
                      (16, "HARMONIC_CALIBRATION_COMMUTATION")]
ODRIVE_0611_PROCEDURE_RESULTS = ["SUCCESS", "BUSY", "CANCELLED", "DISARMED", "NO_RESPONSE", "POLE_PAIR_CPR_MISMATCH",
                                 "PHASE_RESISTANCE_OUT_OF_RANGE", "PHASE_INDUCTANCE_OUT_OF_RANGE", "UNBALANCED_PHASES",
                                 "INVALID_MOTOR_TYPE", "ILLEGAL_HALL_STATE", "TIMEOUT", "HOMING_WITHOUT_ENDSTOP",
                                 "INVALID_STATE", "NOT_CALIBRATED", "NOT_CONVERGING", "REQUESTED_CURRENT_TOO_HIGH"]


def test_every_0611_error_state_and_procedure_result_is_named():
    assert od.ODRIVE_ERRORS == ODRIVE_0611_ERRORS
    assert sorted(od.AXIS_STATE_NAMES.items()) == ODRIVE_0611_STATES
    assert [od.PROCEDURE_RESULTS[i] for i in range(17)] == ODRIVE_0611_PROCEDURE_RESULTS


def test_golden_version_and_05_heartbeat_frames():
    # Get_Version of fw 0.6.11 on hw 4.4.58 (protocols.md 5 layout): protocol 2, hw 4 4 58, fw 0 6 11, released
    fw = od.decode_version(bytes.fromhex("0204043a00060b00"))
    assert (fw.version, fw.hardware, fw.protocol, fw.supported, fw.fw05) == ((0, 6, 11), (4, 4, 58), 2, True, False)
    assert str(fw) == "0.6.11 (hardware 4.4.58, CAN protocol 2)"
    assert not od.decode_version(bytes.fromhex("0204043a00070000")).supported  # 0.7.0
    # 0.5 heartbeat: axis error WATCHDOG_TIMER_EXPIRED (0x800), IDLE, no flags, Trajectory_Done (bit 63)
    hb = od.decode_heartbeat(bytes.fromhex("0008000001000080"), fw05=True)
    assert (hb.axis_error, hb.axis_state, hb.trajectory_done, hb.motor_error) == (0x800, 1, True, False)
    assert od.error_names(0x800, od.AXIS_ERRORS_05) == "WATCHDOG_TIMER_EXPIRED"
    assert od.error_names(0x800) == "DC_BUS_OVER_REGEN_CURRENT"  # the same bit in 0.6
    hb = od.decode_heartbeat(bytes.fromhex("4000000001010000"), fw05=True)  # MOTOR_FAILED, motor error flag
    assert hb.motor_error and not hb.encoder_error and not hb.controller_error
    assert od.heartbeat_fits_05(bytes.fromhex("0008000001000080"))
    assert not od.heartbeat_fits_05(bytes.fromhex("0000000001030000"))  # 0.6: procedure result DISARMED


class Rig:
    def __init__(self, firmware, driver_kw=None, drive_kw=None):
        self.channel = uuid.uuid4().hex
        self.dev_bus = can.Bus(interface="virtual", channel=self.channel)
        self.sniffer = can.Bus(interface="virtual", channel=self.channel)
        self.drive = EmulatedODrive(self.dev_bus, firmware=firmware, vel_ramp_rate_rev_s2=10.0,
                                    **(drive_kw or {})).start()
        self.tables = []
        self.driver_kw = driver_kw or {}

    def table(self, **kw):
        t = ODriveCanTable(channel=self.channel, **{**self.driver_kw, **kw})
        self.tables.append(t)
        return t

    def commands(self):
        return [m.arbitration_id & 0x1F for m in iter(lambda: self.sniffer.recv(0.0), None)
                if not m.is_remote_frame and m.arbitration_id >> 5 == 0]

    def close(self):
        for t in self.tables:
            t.close()
        self.drive.close()
        self.dev_bus.shutdown()
        self.sniffer.shutdown()


@pytest.fixture
def rig():
    made = []

    def make(*a, **kw):
        made.append(Rig(*a, **kw))
        return made[-1]

    yield make
    for r in made:
        r.close()


def wait_for(predicate, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.005)
    raise AssertionError(f"{what} not within {timeout_s} s")


def test_firmware_06_is_identified_by_get_version(rig):
    r = rig("0.6.11")
    table = r.table(vel_ramp_rate_endpoint=VEL_RAMP_RATE_ENDPOINT)
    table.connect()
    assert table.firmware.version == (0, 6, 11) and table.drive_ramps


def test_firmware_05_is_identified_and_driven_with_its_own_error_names(rig):
    r = rig("0.5.6", drive_kw=dict(watchdog_timeout_s=0.3))
    table = r.table(vel_ramp_rate_endpoint=VEL_RAMP_RATE_ENDPOINT)  # no RxSdo in 0.5: the host ramps instead
    table.connect()
    assert table.firmware.fw05 and table.firmware.version is None and not table.drive_ramps
    table.enable()
    table.set_rate(1.0, 10.0)
    wait_for(lambda: abs(r.drive.snapshot().rate_rad_s - 1.0) < 1e-6, 1.0, "1 rad/s on the 0.5 drive")
    assert od.CMD_RX_SDO not in r.commands()  # 0x04 is Get_Encoder_Error in 0.5: never written
    table.close()  # benchctl dies: the 0.5 drive's watchdog disarms it
    wait_for(lambda: r.drive.snapshot().idle, 1.0, "watchdog disarm")
    other = r.table()
    other.connect()
    with pytest.raises(TableFault, match=r"axis error WATCHDOG_TIMER_EXPIRED \(0x00000800\), axis state IDLE$"):
        other.state()  # not DC_BUS_OVER_REGEN_CURRENT, the 0.6 name of bit 0x800
    other.enable()  # Clear_Errors works on 0.5 too
    other.set_rate(0.5, 10.0)
    r.drive.inject_fault("over_current")
    with pytest.raises(TableFault, match=r"MOTOR_FAILED \(0x00000040\), motor error flag set"):
        wait_for(lambda: other.state() and False, 1.0, "fault")


@pytest.mark.parametrize("firmware", ["0.7.0", "0.4.12"])
def test_other_firmware_is_refused_by_name_before_anything_moves(rig, firmware):
    r = rig(firmware)
    table = r.table()
    with pytest.raises(DriverError, match=rf"firmware {firmware} \(hardware 4.4.58, CAN protocol 2\) is not supported"):
        table.connect()
    moving = {od.CMD_SET_AXIS_STATE, od.CMD_SET_INPUT_VEL, od.CMD_SET_CONTROLLER_MODE, od.CMD_CLEAR_ERRORS}
    assert not moving & set(r.commands())


def test_no_version_answer_and_no_05_heartbeat_is_refused(rig):
    r = rig("0.6.11")
    r.drive._answer_rtr = lambda cmd, t, f=r.drive._answer_rtr: [] if cmd == 0 else f(cmd, t)  # deaf to Get_Version
    r.drive._procedure_result = 3  # its last procedure ended DISARMED: heartbeat byte 5 = 3, no 0.5 flag
    with pytest.raises(DriverError, match="not of the 0.5 layout either"):
        r.table().connect()
    assert not {od.CMD_SET_AXIS_STATE, od.CMD_SET_INPUT_VEL} & set(r.commands())


@pytest.mark.parametrize("late_version,supported", [("0204043a00060b00", True), ("0204043a00070000", False)])
def test_a_late_get_version_answer_corrects_the_identification(rig, late_version, supported):
    """A 0.6 drive whose answer came after the wait was taken for 0.5; a 0.5 drive never sends on cmd 0."""
    r = rig("0.6.11")
    r.drive._answer_rtr = lambda cmd, t, f=r.drive._answer_rtr: [] if cmd == 0 else f(cmd, t)  # answers late
    table = r.table()
    table.connect()
    assert table.firmware.fw05
    r.dev_bus.send(can.Message(arbitration_id=0x000, is_extended_id=False, data=bytes.fromhex(late_version)))
    wait_for(lambda: not table.firmware.fw05, 1.0, "identification corrected")
    if supported:
        assert table.firmware.version == (0, 6, 11) and table.fault is None
    else:
        assert "firmware 0.7.0 (hardware 4.4.58, CAN protocol 2) is not supported" in table.fault
        with pytest.raises(TableFault, match="not supported"):
            table.state()
        with pytest.raises(DriverError, match="not supported"):
            table.enable()  # not even after a fault reset
        assert not {od.CMD_SET_AXIS_STATE, od.CMD_SET_INPUT_VEL, od.CMD_CLEAR_ERRORS} & set(r.commands())
