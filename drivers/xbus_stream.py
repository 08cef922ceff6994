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
from drivers.xbus import FLOAT_XDI_COUNT, INT_XDI_STRUCT, XDI_FORMAT_MASK, XDI_TYPE_MASK, Precision

# numpy type of each integer XDI's payload
_INT_TYPES = {size: np.dtype(code) for size, code in ((1, "u1"), (2, ">u2"), (4, ">u4"))}
# value bytes per number, and how a group of them becomes float64: (wire type, scale)
GENERAL_PIECE_FRAMES = 4  # bytes handed to the general parser at a time, in frames of the layout
_FLOAT_GROUPS = {Precision.F32: (">f4", 1.0), Precision.F64: (">f8", 1.0), Precision.FP1220: (">i4", 2.0**-20)}


@dataclass(frozen=True)
class FrameBlock:
    """``n`` MTData2 frames of one layout: ``values[key]`` is an int64 array (n,) for integer XDIs and a float64
    array (n, count) for float XDIs (``key`` = XDI with the format bits clear, as ``decode_mtdata2`` gives)."""

    n: int
    values: dict


class FixedLayout:
    """The layout of one MTData2 frame (see the module docstring); None from :meth:`of` when a packet is not
    a plain number (UtcTime, unknown XDIs): such streams keep the general path."""

    def __init__(self, frame: bytes, header_pos: np.ndarray, groups: list, fields: dict):
        self.frame_bytes = len(frame)
        self.head = frame[:4]  # preamble, BID, MID, LEN: the quick test of a row before the vector one
        self._header_pos = header_pos
        self._header_val = np.frombuffer(frame, np.uint8)[header_pos].copy()
        self._groups = groups  # (value byte positions (m,), wire dtype, scale, [(key, first value, count), ...])
        self.fields = fields  # key -> XDI as sent
        self._cache_n = -1

    @classmethod
    def of(cls, frame: bytes) -> "FixedLayout | None":
        """The layout of a complete standard-length MTData2 ``frame`` (preamble to checksum)."""
        if len(frame) < 5 or frame[2] != xbus.Mid.MT_DATA2 or frame[3] == xbus.EXTENDED_LENGTH_MARK:
            return None
        payload, base = frame[4:-1], 4
        header = [0, 1, 2, 3]
        by_type: dict = {}  # (wire dtype, scale) -> [(key, byte positions of the values, count)]
        fields = {}
        j = 0
        while j < len(payload):
            if j + 3 > len(payload):
                return None
            xdi, size = (payload[j] << 8) | payload[j + 1], payload[j + 2]
            start = base + j + 3
            header += [base + j, base + j + 1, base + j + 2]
            key, precision = xdi & XDI_TYPE_MASK, xdi & XDI_FORMAT_MASK
            if key in INT_XDI_STRUCT:
                if size != INT_XDI_STRUCT[key].size:
                    return None
                entries = [((_INT_TYPES[size], 1.0), list(range(start, start + size)), 0)]
            elif key in FLOAT_XDI_COUNT:
                count = FLOAT_XDI_COUNT[key]
                if size != count * xbus.PRECISION_BYTES[precision]:
                    return None
                if precision == Precision.FP1632:  # u32 fraction then i16 integer part, per value
                    fr = [p for k in range(count) for p in range(start + 6 * k, start + 6 * k + 4)]
                    ip = [p for k in range(count) for p in range(start + 6 * k + 4, start + 6 * k + 6)]
                    entries = [((np.dtype(">u4"), 2.0**-32), fr, count), ((np.dtype(">i2"), 1.0), ip, count)]
                else:
                    wire, scale = _FLOAT_GROUPS[precision]
                    entries = [((np.dtype(wire), scale), list(range(start, start + size)), count)]
            else:
                return None  # UtcTime, unknown XDIs: general path
            if key in fields:
                return None
            fields[key] = xdi
            for kind, positions, count in entries:
                by_type.setdefault(kind, []).append((key, positions, count))
            j += 3 + size
        if j != len(payload):
            return None
        groups = []
        for (wire, scale), members in by_type.items():
            positions, spans, first = [], [], 0
            for key, pos, count in members:
                n_values = max(count, 1)
                spans.append((key, first, count))
                positions += pos
                first += n_values
            groups.append((np.array(positions, np.intp), wire, scale, spans))
        return cls(bytes(frame), np.array(header, np.intp), groups, fields)

    def matches(self, frame: bytes) -> bool:
        """Whether a (checksum-valid) frame has this layout."""
        return len(frame) == self.frame_bytes and bool(
            (np.frombuffer(frame, np.uint8)[self._header_pos] == self._header_val).all())

    def _indices(self, n: int) -> None:
        """Flat byte indices of the header and value bytes of the first rows (cached; grown as needed)."""
        if n > self._cache_n:
            n = max(n, 2 * self._cache_n, 64)
            rows = (np.arange(n, dtype=np.intp) * self.frame_bytes)[:, None]
            self._hdr_idx = (rows + self._header_pos).ravel()
            self._hdr_expect = np.tile(self._header_val, n)
            self._sum_idx = rows.ravel()
            self._val_idx = [(rows + pos).ravel() for pos, _, _, _ in self._groups]
            self._cache_n = n

    def leading_frames(self, buf: np.ndarray) -> int:
        """How many whole frames at the start of ``buf`` (uint8) have this layout's header and a valid
        checksum, one after the other."""
        n = len(buf) // self.frame_bytes
        if n == 0:
            return 0
        self._indices(n)
        h = len(self._header_pos)
        bad_header = buf.take(self._hdr_idx[: n * h]) != self._hdr_expect[: n * h]
        # checksum: the sum of BID..CS is 0 mod 256. reduceat sums bytes 1..L-1 of each frame plus the next
        # frame's preamble (0xFA, checked above); the last frame's sum stops at its own checksum
        sums = np.add.reduceat(buf[1 : n * self.frame_bytes], self._sum_idx[:n], dtype=np.uint32) & 0xFF
        sums[:-1] ^= 0xFA
        if not bad_header.any() and not sums.any():
            return n
        bad = bad_header.reshape(n, h).any(axis=1) | (sums != 0)
        return int(np.argmax(bad))

    def decode(self, buf: np.ndarray, n: int) -> FrameBlock:
        """The values of the first ``n`` frames of ``buf`` (see FrameBlock)."""
        self._indices(n)
        values: dict = {}
        for (pos, wire, scale, spans), idx in zip(self._groups, self._val_idx):
            numbers = buf.take(idx[: n * len(pos)]).view(wire).reshape(n, -1)
            for key, first, count in spans:
                if count == 0:  # an integer XDI
                    values[key] = numbers[:, first].astype(np.int64)
                    continue
                part = numbers[:, first : first + count].astype(np.float64)
                if scale != 1.0:
                    part *= scale
                values[key] = values[key] + part if key in values else part  # 16.32: fraction + integer part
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
        mv = memoryview(data).cast("B")
        end, p = len(mv), 0
        layout = self.layout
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
