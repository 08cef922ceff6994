"""The Xbus stream path over numpy arrays: framing, checksum and MTData2 decoding of many frames at once.

A streaming MTi sends one frame layout over and over (the same packets in the same order and number formats,
so the same length). :class:`FixedLayout` is learned from one such frame: the frame length, the bytes that
must repeat (preamble, BID, MID, LEN, every packet's XDI and size) and where each value lies.
:class:`XbusStreamParser` is :class:`drivers.xbus.XbusParser` (whose general path it keeps and whose result it
gives, frame for frame) with a fast path: at a point where the general parser would look for the next frame,
it views the bytes as rows of one frame length and accepts the leading rows whose repeated bytes match and
whose checksum holds, a handful of array operations for any number of frames; the first row that does not
(corruption, garbage, another message) and everything after it in that chunk go the general way. Each such
row is exactly the frame the general parser would accept there: it starts with 0xFA at the scan position, its
BID is the master's, its checksum holds and its packets tile the payload (the layout's do).

``feed_batches`` returns, in stream order, :class:`FrameBlock` items (many fast-path frames decoded into
arrays) and :class:`drivers.xbus.Message` items (everything else, MTData2 of other layouts included).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers import xbus
from drivers.base import SAMPLE_DTYPE, DeviceError, ProtocolError, SampleBatch
from drivers.xbus import FLOAT_XDI_COUNT, INT_XDI_STRUCT, XDI_FORMAT_MASK, XDI_TYPE_MASK, Precision, Xdi

# numpy type of each integer XDI's payload
_INT_TYPES = {size: np.dtype(code) for size, code in ((1, "u1"), (2, ">u2"), (4, ">u4"))}
GENERAL_PIECE_FRAMES = 4  # bytes handed to the general parser at a time, in frames of the layout
# float XDIs: the numbers as sent, and as decoded (fixed point then scaled: 12.20 by 2^-20; 16.32 is the
# fraction (u32) then the integer part (i16), value = integer + fraction 2^-32)
_WIRE_FLOATS = {Precision.F32: ">f4", Precision.F64: ">f8", Precision.FP1220: ">i4",
                Precision.FP1632: np.dtype([("f", ">u4"), ("i", ">i2")])}
_NATIVE_FLOATS = {Precision.F32: np.float64, Precision.F64: np.float64, Precision.FP1220: np.float64,
                  Precision.FP1632: np.dtype([("f", np.float64), ("i", np.float64)])}


@dataclass(frozen=True)
class FrameBlock:
    """``n`` MTData2 frames of one layout: ``values[key]`` is an int64 array (n,) for integer XDIs and a float64
    array (n, count) for float XDIs (``key`` = XDI with the format bits clear, as ``decode_mtdata2`` gives)."""

    n: int
    values: dict


class FixedLayout:
    """The layout of one MTData2 frame (see the module docstring); None from :meth:`of` when a packet is not
    a plain number (UtcTime, unknown XDIs): such streams keep the general path.

    A frame of the layout is read as one record of a structured dtype (the values at their offsets, big-endian
    as sent) and converted to native numbers in one cast; the header bytes are gathered and compared at once."""

    def __init__(self, frame: bytes, header_pos: list, names: list, wire: list, native: list, offsets: list,
                 kinds: dict):
        self.frame_bytes = len(frame)
        self.head = frame[:4]  # preamble, BID, MID, LEN: the quick test of a row before the vector one
        self._header_pos = np.array(header_pos, np.intp)
        self._header_val = np.frombuffer(frame, np.uint8)[self._header_pos].copy()
        self._wire = np.dtype({"names": names, "formats": wire, "offsets": offsets, "itemsize": len(frame)})
        self._native = np.dtype({"names": names, "formats": native})
        self._kinds = kinds  # key -> (field name, precision or None for an integer)
        self._cache_n = -1

    @classmethod
    def of(cls, frame: bytes) -> "FixedLayout | None":
        """The layout of a complete standard-length MTData2 ``frame`` (preamble to checksum)."""
        if len(frame) < 5 or frame[2] != xbus.Mid.MT_DATA2 or frame[3] == xbus.EXTENDED_LENGTH_MARK:
            return None
        payload, base = frame[4:-1], 4
        header, names, wire, native, offsets, kinds = [0, 1, 2, 3], [], [], [], [], {}
        j = 0
        while j < len(payload):
            if j + 3 > len(payload):
                return None
            xdi, size = (payload[j] << 8) | payload[j + 1], payload[j + 2]
            header += [base + j, base + j + 1, base + j + 2]
            key, precision = xdi & XDI_TYPE_MASK, xdi & XDI_FORMAT_MASK
            if key in kinds:
                return None
            name = f"v{len(names)}"
            if key in INT_XDI_STRUCT:
                if size != INT_XDI_STRUCT[key].size:
                    return None
                wire.append(_INT_TYPES[size])
                native.append(np.int64)
                kinds[key] = (name, None)
            elif key in FLOAT_XDI_COUNT:
                count = FLOAT_XDI_COUNT[key]
                if size != count * xbus.PRECISION_BYTES[precision]:
                    return None
                wire.append((_WIRE_FLOATS[precision], (count,)))
                native.append((_NATIVE_FLOATS[precision], (count,)))
                kinds[key] = (name, precision)
            else:
                return None  # UtcTime, unknown XDIs: general path
            names.append(name)
            offsets.append(base + j + 3)
            j += 3 + size
        if j != len(payload):
            return None
        return cls(bytes(frame), header, names, wire, native, offsets, kinds)

    def matches(self, frame: bytes) -> bool:
        """Whether a (checksum-valid) frame has this layout."""
        return len(frame) == self.frame_bytes and bool(
            (np.frombuffer(frame, np.uint8)[self._header_pos] == self._header_val).all())

    def _indices(self, n: int) -> None:
        """Flat byte indices of the header bytes of the first rows, and what they and the checksums must be
        (cached; grown as needed)."""
        if n > self._cache_n:
            n = max(n, 2 * self._cache_n, 64)
            rows = (np.arange(n, dtype=np.intp) * self.frame_bytes)[:, None]
            self._hdr_idx = (rows + self._header_pos).ravel()
            self._hdr_expect = np.tile(self._header_val, n)
            self._sum_idx = rows.ravel()
            self._sum_expect = np.full(n, 0xFA, np.uint8)  # see leading_frames
            self._cache_n = n

    def leading_frames(self, buf: np.ndarray) -> int:
        """How many whole frames at the start of ``buf`` (uint8) have this layout's header and a valid
        checksum, one after the other."""
        n = len(buf) // self.frame_bytes
        if n == 0:
            return 0
        self._indices(n)
        h = len(self._header_pos)
        header = buf.take(self._hdr_idx[: n * h])
        # checksum: the sum of BID..CS is 0 mod 256. reduceat sums bytes 1..L-1 of each frame plus the next
        # frame's preamble (0xFA, checked with the header); the last frame's sum stops at its own checksum
        sums = np.add.reduceat(buf[1 : n * self.frame_bytes], self._sum_idx[:n], dtype=np.uint8)
        sums[-1] ^= 0xFA
        header_ok = header == self._hdr_expect[: n * h]
        sums_ok = sums == self._sum_expect[:n]
        if header_ok.all() and sums_ok.all():  # (not np.array_equal: its checks cost more than the compare here)
            return n
        bad = ~header_ok.reshape(n, h).all(axis=1) | ~sums_ok
        return int(np.argmax(bad))

    def decode(self, buf: np.ndarray, n: int) -> FrameBlock:
        """The values of the first ``n`` frames of ``buf`` (see FrameBlock)."""
        records = buf[: n * self.frame_bytes].view(self._wire).astype(self._native)
        values: dict = {}
        for key, (name, precision) in self._kinds.items():
            column = records[name]
            if precision == Precision.FP1220:
                column = column * 2.0**-20
            elif precision == Precision.FP1632:  # u32 fraction, then i16 integer part
                column = column["i"] + column["f"] * 2.0**-32
            values[key] = column
        return FrameBlock(n, values)


class XbusStreamParser(xbus.XbusParser):
    """:class:`drivers.xbus.XbusParser` with the fast path of the module docstring (``feed_batches``); ``feed``
    is the general parser, unchanged. The layout is learned from the first fast-decodable MTData2 frame and
    again whenever a frame of another layout streams (``learn`` frames of it in a row)."""

    __slots__ = ("layout", "_candidate", "_candidate_runs", "learn", "fast_frames")

    def __init__(self, bids=None, check_mtdata2: bool = False, learn: int = 2):
        super().__init__(bids, check_mtdata2)
        self.layout: FixedLayout | None = None
        self._candidate: FixedLayout | None = None
        self._candidate_runs = 0
        self.learn = learn
        self.fast_frames = 0

    def feed_batches(self, data) -> list:
        """Bytes in (any chunking); FrameBlock and Message items out, in stream order.

        Where the general parser has nothing pending, its next scan starts at the next byte: a run of frames of
        the layout from there is taken by the fast path. Otherwise (a candidate pending, or bytes that are no
        frame of the layout) the general parser gets a few frames' worth of bytes and the loop tries again."""
        out: list = []
        layout = self.layout
        if layout is not None and self._buf and layout.head.startswith(self._buf[:4]):
            # a frame of the layout split by the chunking (within its first four bytes too): the general scan
            # would start at its first byte, so does the fast one, over the pending bytes and the new ones together
            data = bytes(self._buf) + bytes(data)
            self._buf.clear()
        mv = memoryview(data).cast("B")
        end, p = len(mv), 0
        while p < end:
            if layout is not None and not self._buf and end - p >= layout.frame_bytes and \
                    mv[p : p + 4] == layout.head:
                view = np.frombuffer(mv[p:], np.uint8)
                n = layout.leading_frames(view)
                if n:
                    out.append(layout.decode(view, n))
                    consumed = n * layout.frame_bytes
                    self._offset += consumed
                    self.frames += n
                    self.fast_frames += n
                    p += consumed
                    continue
            frame_bytes = layout.frame_bytes if layout is not None else 64
            pending = len(self._buf)
            k = frame_bytes - pending if 0 < pending < frame_bytes else GENERAL_PIECE_FRAMES * frame_bytes
            out += self._general(mv[p : p + k])
            p += k
            layout = self.layout  # may have been learned meanwhile
        return out

    def _general(self, data) -> list:
        msgs = self.feed(data)
        for msg in msgs:
            if msg.mid == xbus.Mid.MT_DATA2:
                self._learn(msg)
        return msgs

    def _learn(self, msg: xbus.Message) -> None:
        """A layout is taken once ``learn`` MTData2 frames in a row (general path) have it."""
        frame = msg.to_bytes()
        if self.layout is not None and self.layout.matches(frame):
            return  # a frame of the known layout that came the general way (after a disturbance)
        candidate = self._candidate
        if candidate is not None and candidate.matches(frame):
            self._candidate_runs += 1
        else:
            candidate = self._candidate = FixedLayout.of(frame)
            self._candidate_runs = 1
        if candidate is not None and self._candidate_runs >= self.learn:
            self.layout, self._candidate, self._candidate_runs = candidate, None, 0


class Mtdata2Samples:
    """A streaming MTi's bytes to :class:`drivers.base.SampleBatch`: :class:`XbusStreamParser` (fast and
    general path), the device time through ``timebase`` (:class:`drivers.timebase.TimeBase`: checked against
    the PacketCounter, unwrapped). An Error message, or MTData2 without SampleTimeFine, Acceleration and
    RateOfTurn, ends the stream: the samples before it are still returned, the error is raised by the next call
    (``error``)."""

    def __init__(self, parser: XbusStreamParser, timebase, where: str):
        self.parser, self.timebase, self.where = parser, timebase, where
        self._decode = xbus.Mtdata2Decoder()
        self.format_errors = 0  # checksum-valid MTData2 whose packets did not decode
        self.error: Exception | None = None

    def feed(self, data) -> list:
        """Bytes in; the SampleBatches they complete out."""
        return self.items(self.parser.feed_batches(data))

    def items(self, items) -> list:
        """Parser items (FrameBlock, Message) in; SampleBatches out."""
        if self.error is not None:
            raise self.error
        out: list = []
        general: list[dict] = []
        for item in items:
            if isinstance(item, FrameBlock):
                if general:
                    out += self._samples(*_columns(general))
                    general = []
                out += self._samples(item.values, item.n)
            elif item.mid == xbus.Mid.MT_DATA2:
                try:
                    general.append(self._decode(item.data))
                except xbus.XbusFormatError:
                    self.format_errors += 1
            elif item.mid == xbus.Mid.ERROR:
                code = item.data[0] if item.data else -1
                self.error = DeviceError(f"{self.where}: the IMU reported Error {xbus.error_code_name(code)} while "
                                         f"streaming")
                break
            if self.error is not None:
                break
        if general and self.error is None:
            out += self._samples(*_columns(general))
        return out

    def flush(self) -> list:
        """The stream stops: the samples the time base still holds, decided with what is known."""
        decided = self.timebase.flush()
        if not decided:
            return []
        rows = np.concatenate([item for item, _, _ in decided])
        rows["t"] = np.array([t for _, t, _ in decided], np.float64) / self.timebase.tick_hz
        rows["counter"] = [-1 if c is None else c for _, _, c in decided]
        return [SampleBatch.of_records(rows)]

    def _samples(self, values: dict, n: int) -> list:
        if self.error is not None or n == 0:
            return []
        missing = [Xdi(k).name for k in _REQUIRED if k not in values]
        if missing:
            self.error = ProtocolError(f"{self.where}: MTData2 without {', '.join(missing)} (has "
                                       f"{[hex(k) for k in values]}); was the output configuration changed?")
            return []
        stf, counter = values[Xdi.SAMPLE_TIME_FINE], values.get(Xdi.PACKET_COUNTER)
        temp, status = values.get(Xdi.TEMPERATURE), values.get(Xdi.STATUS_WORD)
        temp = np.full(n, np.nan) if temp is None else temp[:, 0]
        status = np.full(n, -1, np.int64) if status is None else status
        accel, gyro = values[Xdi.ACCELERATION], values[Xdi.RATE_OF_TURN]
        try:
            ticks = self.timebase.process_fast(stf, counter)
            if ticks is not None:  # the usual case: every sample follows on, no record array needed
                return [SampleBatch(ticks / self.timebase.tick_hz, accel, gyro, temp,
                                    np.full(n, -1, np.int64) if counter is None else counter, status)]
            rows = np.empty(n, SAMPLE_DTYPE)
            rows["accel"], rows["gyro"], rows["temperature"], rows["status"] = accel, gyro, temp, status
            rows["counter"] = -1 if counter is None else counter
            rows, ticks, counters = self.timebase.process(stf, counter, rows)
        except ProtocolError as exc:
            self.error = exc
            return []
        if len(rows) == 0:
            return []
        rows["t"] = ticks / self.timebase.tick_hz
        rows["counter"] = counters
        return [SampleBatch.of_records(rows)]


_REQUIRED = (Xdi.SAMPLE_TIME_FINE, Xdi.ACCELERATION, Xdi.RATE_OF_TURN)
_USED = {*_REQUIRED, Xdi.PACKET_COUNTER, Xdi.STATUS_WORD, Xdi.TEMPERATURE}


def _columns(decoded: list[dict]) -> tuple[dict, int]:
    """``decode_mtdata2`` results of a few frames as the arrays a FrameBlock holds (keys every frame has)."""
    keys = _USED.intersection(*decoded)
    values = {}
    for key in keys:
        column = [d[key] for d in decoded]
        values[key] = np.array(column, np.float64) if isinstance(column[0], tuple) else np.array(column, np.int64)
    return values, len(decoded)
