"""ODrive CAN Simple on the wire: ids, payloads, enums of firmware 0.6.11 and 0.5.x, firmware identification.

Wire facts: protocols.md section 5; enums from ODrive's own sources (odrive 0.6.11 ``enums.py``; fw-v0.5.x
``axis.hpp``/``can-protocol.csv``). Firmware 0.5.x uses other command ids at 0x03-0x06 (Get_Motor_Error,
Get_Encoder_Error, Get_Sensorless_Error, Set_Axis_Node_ID instead of Get_Error, RxSdo, TxSdo, Address), has no
Get_Version (0x00 is CANopen NMT there), and its heartbeat carries another error field (0.5 Axis.Error) and
three error flags where 0.6 has the procedure result.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

# ----------------------------------------------------------------------------------------------- protocol
CMD_GET_VERSION = 0x00
CMD_HEARTBEAT = 0x01
CMD_ESTOP = 0x02
CMD_GET_ERROR = 0x03
CMD_RX_SDO = 0x04
CMD_SET_AXIS_STATE = 0x07
CMD_GET_ENCODER_ESTIMATES = 0x09
CMD_SET_CONTROLLER_MODE = 0x0B
CMD_SET_INPUT_VEL = 0x0D
CMD_CLEAR_ERRORS = 0x18

AXIS_STATE_IDLE = 1
AXIS_STATE_CLOSED_LOOP_CONTROL = 8
# AxisState of firmware 0.6.11 (odrive 0.6.11 enums.py); 0.5.x has the same values up to 13
AXIS_STATE_NAMES = {0: "UNDEFINED", 1: "IDLE", 2: "STARTUP_SEQUENCE", 3: "FULL_CALIBRATION_SEQUENCE",
                    4: "MOTOR_CALIBRATION", 6: "ENCODER_INDEX_SEARCH", 7: "ENCODER_OFFSET_CALIBRATION",
                    8: "CLOSED_LOOP_CONTROL", 9: "LOCKIN_SPIN", 10: "ENCODER_DIR_FIND", 11: "HOMING",
                    12: "ENCODER_HALL_POLARITY_CALIBRATION", 13: "ENCODER_HALL_PHASE_CALIBRATION",
                    14: "ANTICOGGING_CALIBRATION", 15: "HARMONIC_CALIBRATION", 16: "HARMONIC_CALIBRATION_COMMUTATION"}
AXIS_STATE_NAMES_05 = {k: v for k, v in AXIS_STATE_NAMES.items() if k <= 13}
# ProcedureResult of firmware 0.6.11 (heartbeat byte 5)
PROCEDURE_RESULTS = {0: "SUCCESS", 1: "BUSY", 2: "CANCELLED", 3: "DISARMED", 4: "NO_RESPONSE",
                     5: "POLE_PAIR_CPR_MISMATCH", 6: "PHASE_RESISTANCE_OUT_OF_RANGE", 7: "PHASE_INDUCTANCE_OUT_OF_RANGE",
                     8: "UNBALANCED_PHASES", 9: "INVALID_MOTOR_TYPE", 10: "ILLEGAL_HALL_STATE", 11: "TIMEOUT",
                     12: "HOMING_WITHOUT_ENDSTOP", 13: "INVALID_STATE", 14: "NOT_CALIBRATED", 15: "NOT_CONVERGING",
                     16: "REQUESTED_CURRENT_TOO_HIGH"}
CONTROL_MODE_VELOCITY = 2
INPUT_MODE_VEL_RAMP = 2
SDO_OPCODE_WRITE = 1

# ODriveError bits of firmware 0.6.11 (odrive 0.6.11 enums.py, ODriveEnums.h)
ODRIVE_ERRORS = {
    0x1: "INITIALIZING", 0x2: "SYSTEM_LEVEL", 0x4: "TIMING_ERROR", 0x8: "MISSING_ESTIMATE", 0x10: "BAD_CONFIG",
    0x20: "DRV_FAULT", 0x40: "MISSING_INPUT", 0x100: "DC_BUS_OVER_VOLTAGE", 0x200: "DC_BUS_UNDER_VOLTAGE",
    0x400: "DC_BUS_OVER_CURRENT", 0x800: "DC_BUS_OVER_REGEN_CURRENT", 0x1000: "CURRENT_LIMIT_VIOLATION",
    0x2000: "MOTOR_OVER_TEMP", 0x4000: "INVERTER_OVER_TEMP", 0x8000: "VELOCITY_LIMIT_VIOLATION",
    0x10000: "POSITION_LIMIT_VIOLATION", 0x20000: "REQUESTED_CURRENT_TOO_HIGH", 0x1000000: "WATCHDOG_TIMER_EXPIRED", 0x2000000: "ESTOP_REQUESTED",
    0x4000000: "SPINOUT_DETECTED", 0x8000000: "BRAKE_RESISTOR_DISARMED", 0x10000000: "THERMISTOR_DISCONNECTED",
    0x40000000: "CALIBRATION_ERROR",
}


# Axis.Error bits of firmware 0.5.x (fw-v0.5.x axis.hpp; 0x2..0x20 and 0x400 only up to 0.5.0): the heartbeat's
# u32 of a 0.5 drive. 0x800 is WATCHDOG_TIMER_EXPIRED here, DC_BUS_OVER_REGEN_CURRENT in 0.6.
AXIS_ERRORS_05 = {
    0x1: "INVALID_STATE", 0x2: "DC_BUS_UNDER_VOLTAGE", 0x4: "DC_BUS_OVER_VOLTAGE", 0x8: "CURRENT_MEASUREMENT_TIMEOUT",
    0x10: "BRAKE_RESISTOR_DISARMED", 0x20: "MOTOR_DISARMED", 0x40: "MOTOR_FAILED",
    0x80: "SENSORLESS_ESTIMATOR_FAILED", 0x100: "ENCODER_FAILED", 0x200: "CONTROLLER_FAILED",
    0x400: "POS_CTRL_DURING_SENSORLESS", 0x800: "WATCHDOG_TIMER_EXPIRED", 0x1000: "MIN_ENDSTOP_PRESSED",
    0x2000: "MAX_ENDSTOP_PRESSED", 0x4000: "ESTOP_REQUESTED", 0x20000: "HOMING_WITHOUT_ENDSTOP",
    0x40000: "OVER_TEMP", 0x80000: "UNKNOWN_POSITION",
}


def error_names(bits: int, table: dict[int, str] = ODRIVE_ERRORS) -> str:
    """Error bit field in words, e.g. ``CURRENT_LIMIT_VIOLATION|WATCHDOG_TIMER_EXPIRED`` (``table``: the
    firmware's, ODRIVE_ERRORS for 0.6, AXIS_ERRORS_05 for 0.5)."""
    names = [name for bit, name in table.items() if bits & bit]
    unknown = bits & ~sum(table)
    if unknown:
        names.append(f"0x{unknown:08x}")
    return "|".join(names) or "none"


def arbitration_id(node: int, cmd: int) -> int:
    """11-bit CAN Simple id ``node << 5 | cmd`` (protocols.md 5)."""
    if not 0 <= node <= 63:
        raise ValueError(f"ODrive node id must be 0..63, got {node}")
    if not 0 <= cmd <= 31:
        raise ValueError(f"ODrive command id must be 0..31, got {cmd}")
    return node << 5 | cmd


def split_id(arb_id: int) -> tuple[int, int]:
    """(node, cmd) of an 11-bit CAN Simple id."""
    return arb_id >> 5, arb_id & 0x1F


def encode_set_input_vel(vel_rev_s: float, torque_ff_nm: float = 0.0) -> bytes:
    return struct.pack("<ff", vel_rev_s, torque_ff_nm)


def encode_set_controller_mode(control_mode: int, input_mode: int) -> bytes:
    return struct.pack("<II", control_mode, input_mode)


def encode_set_axis_state(state: int) -> bytes:
    # DLC 8 as in ODrive's generated message definitions; the drive reads the first u32
    return struct.pack("<II", state, 0)


def encode_clear_errors(identify: bool = False) -> bytes:
    return bytes([1 if identify else 0])


def encode_rx_sdo_write_f32(endpoint_id: int, value: float) -> bytes:
    return struct.pack("<BHBf", SDO_OPCODE_WRITE, endpoint_id, 0, value)


@dataclass(frozen=True)
class Heartbeat:
    """A heartbeat. 0.6: axis_error is the ODriveError field, procedure_result byte 5. 0.5: axis_error is the
    0.5 Axis.Error field and bytes 5..7 are the motor / encoder / controller error flags (bits 40, 48, 56)."""

    axis_error: int
    axis_state: int
    procedure_result: int
    trajectory_done: bool
    motor_error: bool = False
    encoder_error: bool = False
    controller_error: bool = False
    raw: bytes = b""


def decode_heartbeat(data: bytes, fw05: bool = False) -> Heartbeat:
    """Heartbeat (0x01) of firmware 0.6 (default) or 0.5 (``fw05``; protocols.md 5)."""
    if len(data) < 5:
        raise ValueError(f"ODrive heartbeat needs >= 5 data bytes, got {len(data)}: {bytes(data).hex(' ')}")
    data = bytes(data)
    axis_error, axis_state = struct.unpack_from("<IB", data)
    if fw05:
        flags = data[5:8].ljust(3, b"\0")
        return Heartbeat(axis_error, axis_state, 0, bool(flags[2] & 0x80), bool(flags[0]), bool(flags[1]),
                         bool(flags[2] & 0x7F), data)
    procedure_result = data[5] if len(data) > 5 else 0
    trajectory_done = bool(data[6] & 1) if len(data) > 6 else False
    return Heartbeat(axis_error, axis_state, procedure_result, trajectory_done, raw=data)


def heartbeat_fits_05(data: bytes) -> bool:
    """Bytes 5..7 can be 0.5's three error flags (0/1 each, bit 63 Trajectory_Done) rather than 0.6's
    procedure result, trajectory bit and reserved byte; 0.6 never sets byte 7, 0.5.3+ sets its bit 7 when no
    trajectory runs."""
    data = bytes(data)
    return len(data) == 8 and data[5] <= 1 and data[6] <= 1 and data[7] & 0x7F <= 1


@dataclass(frozen=True)
class Firmware:
    """What the drive runs: ``version`` (major, minor, revision) or None when it has no Get_Version (0.5.x);
    ``hardware`` (major, minor, variant) and ``protocol`` from Get_Version."""

    version: tuple[int, int, int] | None
    hardware: tuple[int, int, int] | None = None
    protocol: int | None = None
    unreleased: bool = False

    @property
    def fw05(self) -> bool:
        return self.version is None or self.version[:2] == (0, 5)

    @property
    def supported(self) -> bool:
        return self.fw05 or self.version[:2] == (0, 6)

    def __str__(self) -> str:
        if self.version is None:
            return "0.5.x (no Get_Version answer; heartbeat of the 0.5 layout)"
        v = ".".join(map(str, self.version)) + ("-dev" if self.unreleased else "")
        hw = ".".join(map(str, self.hardware)) if self.hardware else "?"
        return f"{v} (hardware {hw}, CAN protocol {self.protocol})"


def decode_version(data: bytes) -> Firmware:
    """Get_Version (0x00, firmware 0.6): protocol u8, hw major/minor/variant, fw major/minor/revision, unreleased."""
    if len(data) < 8:
        raise ValueError(f"ODrive Get_Version needs 8 data bytes, got {len(data)}: {bytes(data).hex(' ')}")
    p, h1, h2, h3, f1, f2, f3, dev = bytes(data[:8])
    return Firmware((f1, f2, f3), (h1, h2, h3), p, bool(dev))


def decode_encoder_estimates(data: bytes) -> tuple[float, float]:
    """(pos rev, vel rev/s) from Get_Encoder_Estimates."""
    if len(data) < 8:
        raise ValueError(f"ODrive encoder estimates need 8 data bytes, got {len(data)}: {bytes(data).hex(' ')}")
    pos, vel = struct.unpack_from("<ff", data)
    return pos, vel




