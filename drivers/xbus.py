"""Xsens Xbus framing and MTData2 parsing: pure code, bytes in (any chunking) -> messages out.

Wire facts are in ``reference/protocols.md`` section 1 (einride/xsens-go, ethz-asl xsens driver, Xsens
xspublic ``xbus.h``):

    standard : FA | BID | MID | LEN (0..254)      | DATA[LEN] | CS
    extended : FA | BID | MID | FF | LEN_HI LEN_LO | DATA[LEN] | CS     (LEN <= 2048, u16 big-endian)

``CS`` makes ``sum(BID..CS) & 0xFF == 0``. All payload fields are big-endian.

Nothing here does I/O. :class:`XbusParser` turns a byte stream into :class:`Message` objects and never raises;
:func:`decode_mtdata2` and the other payload decoders raise :class:`XbusFormatError` (a
:class:`drivers.base.ProtocolError`) for a payload that does not follow the protocol, and the builders raise it
for values that cannot be encoded. Those are the only exceptions of this module.
"""

from __future__ import annotations

import enum
import math
import operator
import struct
from dataclasses import dataclass
from typing import Any, Iterable, NamedTuple

from drivers.base import ProtocolError

PREAMBLE = 0xFA
BID_MASTER = 0xFF
EXTENDED_LENGTH_MARK = 0xFF
MAX_STANDARD_LENGTH = 254
MAX_EXTENDED_LENGTH = 2048
MAX_FRAME_BYTES = 6 + MAX_EXTENDED_LENGTH + 1

SAMPLE_TIME_FINE_HZ = 10_000  # SampleTimeFine ticks per second (100 us)


class XbusFormatError(ProtocolError):
    """A payload that does not follow the Xbus/MTData2 layout, or a value that cannot be encoded."""


class Mid(enum.IntEnum):
    """Message identifiers used here (xsxbusmessageid.h). The acknowledgement of MID m is m + 1."""

    REQ_DID = 0x00
    DEVICE_ID = 0x01
    REQ_CONFIGURATION = 0x0C
    CONFIGURATION = 0x0D
    GOTO_MEASUREMENT = 0x10
    GOTO_MEASUREMENT_ACK = 0x11
    REQ_FW_REV = 0x12
    FIRMWARE_REV = 0x13
    SET_BAUDRATE = 0x18  # empty payload = request
    SET_BAUDRATE_ACK = 0x19
    REQ_PRODUCT_CODE = 0x1C
    PRODUCT_CODE = 0x1D
    GOTO_CONFIG = 0x30
    GOTO_CONFIG_ACK = 0x31
    MT_DATA2 = 0x36
    WAKEUP = 0x3E
    WAKEUP_ACK = 0x3F
    RESET = 0x40
    RESET_ACK = 0x41
    ERROR = 0x42
    WARNING = 0x43
    SET_OUTPUT_CONFIGURATION = 0xC0  # empty payload = request
    OUTPUT_CONFIGURATION = 0xC1


class ErrorCode(enum.IntEnum):
    """Codes of the Error message (einride ``errorcode.go``)."""

    INVALID_PERIOD = 3
    INVALID_MESSAGE = 4
    TIMER_OVERFLOW = 30
    BAUDRATE_INVALID = 32
    INVALID_PARAM = 33
    DEVICE_ERROR = 40
    DATA_OVERFLOW = 41
    BUFFER_OVERFLOW = 42


def error_code_name(code: int) -> str:
    """``'InvalidMessage (4)'`` for a known code, ``'unknown error (99)'`` otherwise."""
    try:
        name = "".join(w.capitalize() for w in ErrorCode(code).name.split("_"))
    except ValueError:
        name = "unknown error"
    return f"{name} ({code})"


class Xdi(enum.IntEnum):
    """MTData2 data identifiers with the format bits clear (``xdi & XDI_TYPE_MASK``)."""

    UTC_TIME = 0x1010
    PACKET_COUNTER = 0x1020
    SAMPLE_TIME_FINE = 0x1060
    SAMPLE_TIME_COARSE = 0x1070
    QUATERNION = 0x2010
    EULER_ANGLES = 0x2030
    DELTA_V = 0x4010
    ACCELERATION = 0x4020
    FREE_ACCELERATION = 0x4030
    ACCELERATION_HR = 0x4040
    RATE_OF_TURN = 0x8020
    DELTA_Q = 0x8030
    RATE_OF_TURN_HR = 0x8040
    TEMPERATURE = 0x0810
    MAGNETIC_FIELD = 0xC020
    STATUS_BYTE = 0xE010
    STATUS_WORD = 0xE020


XDI_TYPE_MASK = 0xF8F0  # group and type; bits 3..2 coordinate system, 1..0 number format
XDI_FORMAT_MASK = 0x0003
OUTPUT_FREQ_MAX = 0xFFFF  # in SetOutputConfiguration: "as fast as the device goes" (0x0000 too)


class Precision(enum.IntEnum):
    """Number format of a float XDI (its two low bits)."""

    F32 = 0
    FP1220 = 1  # fixed point 12.20, 4 bytes
    FP1632 = 2  # fixed point 16.32, 6 bytes
    F64 = 3


PRECISION_BYTES = {Precision.F32: 4, Precision.FP1220: 4, Precision.FP1632: 6, Precision.F64: 8}

# Float-valued XDIs: number of values per packet.
FLOAT_XDI_COUNT: dict[int, int] = {
    Xdi.QUATERNION: 4,
    Xdi.EULER_ANGLES: 3,
    Xdi.DELTA_V: 3,
    Xdi.ACCELERATION: 3,
    Xdi.FREE_ACCELERATION: 3,
    Xdi.ACCELERATION_HR: 3,
    Xdi.RATE_OF_TURN: 3,
    Xdi.DELTA_Q: 4,
    Xdi.RATE_OF_TURN_HR: 3,
    Xdi.TEMPERATURE: 1,
    Xdi.MAGNETIC_FIELD: 3,
}
# Integer-valued XDIs: struct format of the payload.
INT_XDI_STRUCT: dict[int, struct.Struct] = {
    Xdi.PACKET_COUNTER: struct.Struct(">H"),
    Xdi.SAMPLE_TIME_FINE: struct.Struct(">I"),
    Xdi.SAMPLE_TIME_COARSE: struct.Struct(">I"),
    Xdi.STATUS_BYTE: struct.Struct(">B"),
    Xdi.STATUS_WORD: struct.Struct(">I"),
}
_UTC = struct.Struct(">IHBBBBBB")


@dataclass(frozen=True, slots=True)
class UtcTime:
    """MTData2 UtcTime: nanoseconds within the second, calendar fields, validity flags."""

    ns: int
    year: int
    month: int
    day: int
    hour: int
    minute: int
    second: int
    flags: int


# ----------------------------------------------------------------------------------------------- status word
class Status(enum.IntFlag):
    """StatusWord bits (xsstatusflag.h; same bits on CAN)."""

    SELF_TEST_OK = 1 << 0
    ORIENTATION_VALID = 1 << 1
    GPS_VALID = 1 << 2
    CLIP_ACC_X = 1 << 8
    CLIP_ACC_Y = 1 << 9
    CLIP_ACC_Z = 1 << 10
    CLIP_GYR_X = 1 << 11
    CLIP_GYR_Y = 1 << 12
    CLIP_GYR_Z = 1 << 13
    CLIP_MAG_X = 1 << 14
    CLIP_MAG_Y = 1 << 15
    CLIP_MAG_Z = 1 << 16
    CLIPPING_DETECTED = 1 << 19


STATUS_CLIP_ACC = [Status.CLIP_ACC_X, Status.CLIP_ACC_Y, Status.CLIP_ACC_Z]
STATUS_CLIP_GYR = [Status.CLIP_GYR_X, Status.CLIP_GYR_Y, Status.CLIP_GYR_Z]
STATUS_CLIPPING_MASK = int(0x1FF << 8 | Status.CLIPPING_DETECTED)


def is_clipped(status_word: int | None) -> bool:
    """Whether any sensor clipping flag is set (such a sample must not enter a calibration)."""
    return bool(status_word and status_word & STATUS_CLIPPING_MASK)


# ----------------------------------------------------------------------------------------------- baud codes
BAUD_RATE_TO_CODE = {
    460800: 0x00, 230400: 0x01, 115200: 0x02, 57600: 0x04, 38400: 0x05, 19200: 0x07, 9600: 0x09,
    4800: 0x0B, 2000000: 0x0C, 4000000: 0x0D, 3500000: 0x0E, 921600: 0x80,
}
BAUD_CODE_TO_RATE = {code: rate for rate, code in BAUD_RATE_TO_CODE.items()} | {0x0A: 921600}


# ----------------------------------------------------------------------------------------------- framing
class Message(NamedTuple):
    """One Xbus message (the frame without preamble, length and checksum). A named tuple: cheap to make at
    hundreds of thousands per second."""

    mid: int
    data: bytes = b""
    bid: int = BID_MASTER

    def to_bytes(self) -> bytes:
        return build_message(self.mid, self.data, self.bid)


def checksum(body: bytes | bytearray | memoryview) -> int:
    """The checksum byte for ``body`` = BID..last data byte (preamble excluded)."""
    return -sum(body) & 0xFF


def build_message(mid: int, data: bytes = b"", bid: int = BID_MASTER) -> bytes:
    """One complete frame; extended length is used above 254 data bytes."""
    n = len(data)
    if n <= MAX_STANDARD_LENGTH:
        body = bytes((bid, mid, n)) + data
    elif n <= MAX_EXTENDED_LENGTH:
        body = bytes((bid, mid, EXTENDED_LENGTH_MARK, n >> 8, n & 0xFF)) + data
    else:
        raise XbusFormatError(f"Xbus message 0x{mid:02X}: {n} data bytes, at most {MAX_EXTENDED_LENGTH} fit")
    return b"\xfa" + body + bytes((-sum(body) & 0xFF,))


class XbusParser:
    """Streaming frame parser: ``feed(bytes) -> [Message, ...]`` for any chunking; never raises.

    Resynchronisation: a candidate frame starts at any 0xFA. When its checksum fails (or its extended length is
    impossible) only that 0xFA is dropped and scanning resumes at the next byte, so a valid frame that starts
    inside a corrupted one is still found. The output is exactly the leftmost-first sequence of frames with a
    valid checksum (and, with ``bids``, an accepted bus identifier) in the byte stream, whatever the chunking.

    ``bids``: bus identifiers to accept, e.g. ``{0xFF}`` for a single MTi (it always answers as the master
    BID). Rejecting other BIDs at once makes garbage 256 times less likely to pass for a frame, and a frame
    made up by garbage is the only way a following valid frame can be hidden (its first byte lies inside it).
    ``check_mtdata2``: an MTData2 candidate must also have TLV packets that tile its payload exactly; a
    truncated MTData2 frame completed by the bytes of the next frame then almost never passes.

    Counters: ``frames`` accepted, ``checksum_errors`` (frames with a bad checksum; candidates that start
    inside a frame already counted as bad are not counted again, so one corrupted frame counts once),
    ``header_errors`` (candidates rejected by their header: extended length > 2048, a BID not in ``bids``, or
    MTData2 packets that do not tile the payload),
    ``discarded_bytes`` (bytes that belong to no accepted frame; bytes still pending are not counted).
    """

    __slots__ = ("_buf", "_bids", "_check", "_tile_cache", "_offset", "_bad_until", "frames", "checksum_errors",
                 "header_errors", "discarded_bytes")

    def __init__(self, bids: "set[int] | frozenset[int] | None" = None, check_mtdata2: bool = False) -> None:
        self._buf = bytearray()
        self._bids = None if bids is None else frozenset(bids)
        self._check = check_mtdata2
        self._tile_cache: dict = {}
        self._offset = 0  # stream offset of _buf[0]
        self._bad_until = 0  # stream offset where the last frame counted as bad ends
        self.frames = 0
        self.checksum_errors = 0
        self.header_errors = 0
        self.discarded_bytes = 0

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget pending bytes (after a port flush); counters are kept."""
        self.discarded_bytes += len(self._buf)
        self._offset += len(self._buf)
        self._buf.clear()

    def flush(self) -> list[Message]:
        """The line went idle: what is pending cannot be a frame still in transit. Drop each pending candidate's
        preamble and rescan the rest, as if the stream had ended; returns the frames found behind them."""
        out: list[Message] = []
        buf = self._buf
        while buf:
            self.discarded_bytes += 1
            self._offset += 1
            rest = bytes(buf[1:])
            buf.clear()
            out += self.feed(rest)
        return out

    def feed(self, data: bytes | bytearray | memoryview) -> list[Message]:
        buf = self._buf
        buf += data
        n = len(buf)
        out: list[Message] = []
        append = out.append
        pos = 0
        find = buf.find
        bids = self._bids
        check = self._check
        discarded = header_errors = 0
        while True:
            i = find(0xFA, pos)
            if i < 0:
                discarded += n - pos
                pos = n
                break
            discarded += i - pos
            pos = i
            if n - i < 4:
                break
            if bids is not None and buf[i + 1] not in bids:
                header_errors += 1
                discarded += 1
                pos = i + 1
                continue
            length = buf[i + 3]
            if length == EXTENDED_LENGTH_MARK:
                if n - i < 6:
                    break
                length = (buf[i + 4] << 8) | buf[i + 5]
                if length > MAX_EXTENDED_LENGTH:
                    header_errors += 1
                    discarded += 1
                    pos = i + 1
                    continue
                start = i + 6
            else:
                start = i + 4
            end = start + length + 1
            if end > n:
                break
            if sum(buf[i + 1 : end]) & 0xFF:
                if self._offset + i >= self._bad_until:
                    self.checksum_errors += 1
                    self._bad_until = self._offset + end
                discarded += 1
                pos = i + 1
                continue
            data_bytes = bytes(buf[start : end - 1])
            mid = buf[i + 2]
            if check and mid == 0x36 and not _tiles(data_bytes, self._tile_cache):
                header_errors += 1
                discarded += 1
                pos = i + 1
                continue
            append(Message(mid, data_bytes, buf[i + 1]))
            pos = end
        if pos:
            del buf[:pos]
            self._offset += pos
        self.discarded_bytes += discarded
        self.header_errors += header_errors
        self.frames += len(out)
        return out


def _tiles(payload: bytes, cache: dict) -> bool:
    """Whether MTData2 packets (XDI u16, size u8, data) cover ``payload`` exactly. A stream repeats one layout,
    so the size bytes of the last layout seen at this length (``cache``: length -> (itemgetter of the size
    bytes, their values)) are checked in one step before walking."""
    n = len(payload)
    cached = cache.get(n)
    if cached is not None and cached[0](payload) == cached[1]:
        return True
    j, positions = 0, []
    while j + 3 <= n:
        positions.append(j + 2)
        j += 3 + payload[j + 2]
    if j != n:
        return False
    if len(positions) >= 2:  # itemgetter of one index returns an int, not a tuple
        getter = operator.itemgetter(*positions)
        cache[n] = (getter, getter(payload))
    return True


# ----------------------------------------------------------------------------------------------- numbers
_FP1220_SCALE = float(1 << 20)
_FP1632_SCALE = float(1 << 32)
_FP1220_MIN, _FP1220_MAX = -(1 << 31), (1 << 31) - 1
_FP1632_MIN, _FP1632_MAX = -(1 << 47), (1 << 47) - 1

_FLOAT_STRUCTS: dict[tuple[int, int], struct.Struct] = {}
for _count in set(FLOAT_XDI_COUNT.values()) | {2}:
    _FLOAT_STRUCTS[(_count, Precision.F32)] = struct.Struct(f">{_count}f")
    _FLOAT_STRUCTS[(_count, Precision.FP1220)] = struct.Struct(f">{_count}i")
    _FLOAT_STRUCTS[(_count, Precision.FP1632)] = struct.Struct(">" + "Ih" * _count)
    _FLOAT_STRUCTS[(_count, Precision.F64)] = struct.Struct(f">{_count}d")


def _float_struct(count: int, precision: int) -> struct.Struct:
    s = _FLOAT_STRUCTS.get((count, precision))
    if s is None:
        code = {0: f"{count}f", 1: f"{count}i", 2: "Ih" * count, 3: f"{count}d"}[precision]
        s = _FLOAT_STRUCTS[(count, precision)] = struct.Struct(">" + code)
    return s


def decode_floats(data: bytes | memoryview, precision: int, offset: int = 0, count: int | None = None) -> tuple:
    """``count`` numbers in ``precision`` (protocols.md 1.5/1.6) from ``data[offset:]``."""
    precision = int(precision) & XDI_FORMAT_MASK
    if count is None:
        count = (len(data) - offset) // PRECISION_BYTES[precision]
    raw = _float_struct(count, precision).unpack_from(data, offset)
    if precision == Precision.F32 or precision == Precision.F64:
        return raw
    if precision == Precision.FP1220:
        return tuple(v / _FP1220_SCALE for v in raw)
    # 16.32: u32 fraction then i16 integer part; value = int + frac / 2^32 (= sign-extended i48 / 2^32)
    return tuple(raw[k + 1] + raw[k] / _FP1632_SCALE for k in range(0, 2 * count, 2))


def encode_floats(values: Iterable[float], precision: int) -> bytes:
    """The wire bytes of ``values`` in ``precision``; XbusFormatError when a value does not fit."""
    values = [float(v) for v in values]
    precision = int(precision) & XDI_FORMAT_MASK
    s = _float_struct(len(values), precision)
    if precision in (Precision.F32, Precision.F64):
        try:
            return s.pack(*values)
        except (OverflowError, struct.error) as exc:
            raise XbusFormatError(f"cannot encode {values} as {Precision(precision).name}: {exc}") from None
    if precision == Precision.FP1220:
        ints = [_to_fixed(v, _FP1220_SCALE, _FP1220_MIN, _FP1220_MAX, "12.20") for v in values]
        return s.pack(*ints)
    parts = []
    for v in values:
        i48 = _to_fixed(v, _FP1632_SCALE, _FP1632_MIN, _FP1632_MAX, "16.32")
        parts += (i48 & 0xFFFFFFFF, i48 >> 32)
    return s.pack(*parts)


def _to_fixed(v: float, scale: float, lo: int, hi: int, name: str) -> int:
    if not math.isfinite(v):
        raise XbusFormatError(f"cannot encode {v} in fixed point {name}")
    i = round(v * scale)
    if not lo <= i <= hi:
        raise XbusFormatError(f"{v} is outside the fixed point {name} range [{lo / scale}, {hi / scale}]")
    return i


# ----------------------------------------------------------------------------------------------- MTData2
def decode_mtdata2(payload: bytes | memoryview) -> dict[int, Any]:
    """MTData2 payload -> ``{xdi & XDI_TYPE_MASK: value}``.

    Float XDIs give a tuple of floats in whatever number format each packet carries; integer XDIs an int;
    UtcTime a :class:`UtcTime`. Unknown XDIs are skipped by their size and kept as raw bytes under their full
    XDI. Packets may come in any order. XbusFormatError for a truncated packet or a size that does not match
    the XDI.
    """
    out: dict[int, Any] = {}
    n = len(payload)
    i = 0
    while i < n:
        if n - i < 3:
            raise XbusFormatError(f"MTData2: packet header truncated at byte {i} of {n}")
        xdi = (payload[i] << 8) | payload[i + 1]
        size = payload[i + 2]
        start = i + 3
        i = start + size
        if i > n:
            raise XbusFormatError(f"MTData2: packet 0x{xdi:04X} says {size} bytes, {n - start} left")
        key = xdi & XDI_TYPE_MASK
        count = FLOAT_XDI_COUNT.get(key)
        if count is not None:
            precision = xdi & XDI_FORMAT_MASK
            if size != count * PRECISION_BYTES[precision]:
                raise XbusFormatError(
                    f"MTData2: packet 0x{xdi:04X} ({Xdi(key).name}, {Precision(precision).name}) has {size} bytes,"
                    f" expected {count * PRECISION_BYTES[precision]}"
                )
            out[key] = decode_floats(payload, precision, start, count)
            continue
        s = INT_XDI_STRUCT.get(key)
        if s is not None:
            if size != s.size:
                raise XbusFormatError(f"MTData2: packet 0x{xdi:04X} ({Xdi(key).name}) has {size} bytes, expected {s.size}")
            out[key] = s.unpack_from(payload, start)[0]
        elif key == Xdi.UTC_TIME:
            if size != _UTC.size:
                raise XbusFormatError(f"MTData2: UtcTime packet has {size} bytes, expected {_UTC.size}")
            out[key] = UtcTime(*_UTC.unpack_from(payload, start))
        else:
            out[xdi] = bytes(payload[start:i])
    return out


def encode_mtdata2_packet(xdi: int, value: Any) -> bytes:
    """One TLV packet. Float XDIs take a sequence (or one float for Temperature) in the format of ``xdi``'s low
    bits; integer XDIs an int; UtcTime a :class:`UtcTime`; unknown XDIs raw bytes."""
    key = xdi & XDI_TYPE_MASK
    if key in FLOAT_XDI_COUNT:
        values = (value,) if isinstance(value, (int, float)) else tuple(value)
        if len(values) != FLOAT_XDI_COUNT[key]:
            raise XbusFormatError(f"XDI 0x{xdi:04X} carries {FLOAT_XDI_COUNT[key]} values, got {len(values)}")
        data = encode_floats(values, xdi & XDI_FORMAT_MASK)
    elif key in INT_XDI_STRUCT:
        try:
            data = INT_XDI_STRUCT[key].pack(int(value))
        except struct.error as exc:
            raise XbusFormatError(f"XDI 0x{xdi:04X}: cannot encode {value}: {exc}") from None
    elif key == Xdi.UTC_TIME:
        data = _UTC.pack(*(getattr(value, f) for f in UtcTime.__slots__))
    else:
        data = bytes(value)
    if len(data) > 255:
        raise XbusFormatError(f"XDI 0x{xdi:04X}: {len(data)} bytes do not fit one packet (<= 255)")
    return bytes(((xdi >> 8) & 0xFF, xdi & 0xFF, len(data))) + data


def encode_mtdata2(packets: Iterable[tuple[int, Any]]) -> bytes:
    """MTData2 payload from ``(xdi, value)`` pairs, in the given order."""
    return b"".join(encode_mtdata2_packet(x, v) for x, v in packets)


class Mtdata2Decoder:
    """:func:`decode_mtdata2` with a cache for a stream that repeats one layout (the usual case).

    The layout of the last payload of each length is remembered when every packet is an integer or an f32/f64
    float XDI; a payload whose XDI and size bytes equal it (checked in one C-level step) is unpacked with one
    precompiled struct. Anything else takes the general path, so the result is always that of
    ``decode_mtdata2``.
    """

    def __init__(self) -> None:
        self._layouts: dict[int, tuple] = {}

    def __call__(self, payload: bytes) -> dict[int, Any]:
        layout = self._layouts.get(len(payload))
        if layout is not None:
            check, headers, unpack, fields = layout
            if check(payload) == headers:
                vals = unpack(payload)
                return {key: vals[a] if b == 0 else vals[a:b] for key, a, b in fields}
        out = decode_mtdata2(payload)
        self._learn(payload)
        return out

    def _learn(self, payload: bytes) -> None:
        fmt, positions, fields, j, nvals = [">"], [], [], 0, 0
        while j < len(payload):
            xdi, size = (payload[j] << 8) | payload[j + 1], payload[j + 2]
            key, precision = xdi & XDI_TYPE_MASK, xdi & XDI_FORMAT_MASK
            positions += (j, j + 1, j + 2)
            fmt.append("3x")
            if key in INT_XDI_STRUCT:
                fmt.append(INT_XDI_STRUCT[key].format.lstrip(">"))
                fields.append((key, nvals, 0))
                nvals += 1
            elif key in FLOAT_XDI_COUNT and precision in (Precision.F32, Precision.F64):
                count = FLOAT_XDI_COUNT[key]
                fmt.append(f"{count}{'f' if precision == Precision.F32 else 'd'}")
                fields.append((key, nvals, nvals + count))
                nvals += count
            else:
                return  # fixed point, UtcTime or unknown packets: always the general path
            j += 3 + size
        s = struct.Struct("".join(fmt))
        if s.size != len(payload) or len(positions) < 2:
            return
        getter = operator.itemgetter(*positions)
        self._layouts[len(payload)] = (getter, getter(payload), s.unpack, tuple(fields))


# ----------------------------------------------------------------------------------------------- other payloads
_OUTPUT_ITEM = struct.Struct(">HH")


def encode_output_configuration(items: Iterable[tuple[int, int]]) -> bytes:
    """SetOutputConfiguration payload from ``(xdi, frequency_hz)``; 0xFFFF (or 0) = the maximum."""
    items = list(items)
    if len(items) > 32:
        raise XbusFormatError(f"SetOutputConfiguration takes at most 32 items, got {len(items)}")
    for xdi, freq in items:
        if not (0 <= xdi <= 0xFFFF and 0 <= freq <= 0xFFFF):
            raise XbusFormatError(f"output configuration item (0x{xdi:X}, {freq}) is not two u16")
    return b"".join(_OUTPUT_ITEM.pack(x, f) for x, f in items)


def decode_output_configuration(data: bytes) -> list[tuple[int, int]]:
    """``[(xdi, frequency_hz), ...]`` of a SetOutputConfiguration or its ack."""
    if len(data) % 4:
        raise XbusFormatError(f"output configuration of {len(data)} bytes, expected a multiple of 4")
    return [_OUTPUT_ITEM.unpack_from(data, k) for k in range(0, len(data), 4)]


def decode_device_id(data: bytes) -> int:
    if len(data) not in (4, 8):
        raise XbusFormatError(f"DeviceID of {len(data)} bytes, expected 4 (or 8 on newer devices)")
    return int.from_bytes(data, "big")


def decode_product_code(data: bytes) -> str:
    return bytes(data).split(b"\0", 1)[0].decode("ascii", "replace").strip()


def decode_firmware(data: bytes) -> str:
    """'major.minor.revision' (newer firmware appends build and SVN numbers; shown after a '+')."""
    if len(data) < 3:
        raise XbusFormatError(f"FirmwareRev of {len(data)} bytes, expected at least 3")
    base = f"{data[0]}.{data[1]}.{data[2]}"
    if len(data) >= 11:
        build, svn = struct.unpack_from(">II", data, 3)
        if build or svn:
            base += f"+build{build}.rev{svn}"
    return base


def decode_error(data: bytes) -> int:
    if len(data) < 1:
        raise XbusFormatError("Error message without an error code")
    return data[0]


# ----------------------------------------------------------------------------------------------- builders
def go_to_config() -> bytes:
    return build_message(Mid.GOTO_CONFIG)


def go_to_measurement() -> bytes:
    return build_message(Mid.GOTO_MEASUREMENT)


def req_device_id() -> bytes:
    return build_message(Mid.REQ_DID)


def req_product_code() -> bytes:
    return build_message(Mid.REQ_PRODUCT_CODE)


def req_firmware_rev() -> bytes:
    return build_message(Mid.REQ_FW_REV)


def req_baudrate() -> bytes:
    return build_message(Mid.SET_BAUDRATE)


def set_baudrate(baudrate: int) -> bytes:
    """SetBaudrate with the code for ``baudrate`` (921600 as 0x80, xsbaud.c ``XsBaud_rateToCode``)."""
    try:
        code = BAUD_RATE_TO_CODE[baudrate]
    except KeyError:
        raise XbusFormatError(f"no Xbus baud code for {baudrate} baud; expected one of {sorted(BAUD_RATE_TO_CODE)}") from None
    return build_message(Mid.SET_BAUDRATE, bytes((code,)))


def reset() -> bytes:
    return build_message(Mid.RESET)


def wakeup_ack() -> bytes:
    return build_message(Mid.WAKEUP_ACK)


def set_output_configuration(items: Iterable[tuple[int, int]]) -> bytes:
    return build_message(Mid.SET_OUTPUT_CONFIGURATION, encode_output_configuration(items))


def req_output_configuration() -> bytes:
    return build_message(Mid.SET_OUTPUT_CONFIGURATION)


def error(code: int) -> bytes:
    return build_message(Mid.ERROR, bytes((code & 0xFF,)))


def ack(mid: int, data: bytes = b"") -> bytes:
    return build_message((mid + 1) & 0xFF, data)
