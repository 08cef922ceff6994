"""Fuzzing the Xbus stream parser with random and corrupted bytes.

``run_fuzz`` is shared with ``benchmarks/xbus_throughput.py`` (which runs it on 10^6 bytes and more). The
stream mixes valid frames (standard and extended, MTData2 and others), random garbage rich in 0xFA bytes,
frames with flipped bits and truncated frames, and is fed in random chunks. Checked:

* nothing raises but the documented XbusFormatError (from MTData2 payload decoding);
* the output is exactly the leftmost-first sequence of checksum-valid frames of the whole byte string
  (``reference_frames``, a direct non-streaming statement of the framing rule), whatever the chunking; so no
  frame with a bad checksum is ever accepted;
* every inserted valid frame is recovered, unless garbage just before it happens to form a frame with a valid
  checksum that covers its first byte (a coincidence no parser can tell from data; about 1 in 256 per candidate
  header, counted as ``shadowed`` and kept small);
* every byte is either in an accepted frame, discarded, or still pending.
"""

from __future__ import annotations

import random

import pytest
from dataclasses import dataclass, field

from drivers import xbus
from drivers.xbus import Precision, Xdi


def _tiles(data: bytes) -> bool:
    """MTData2 packets (XDI u16, size u8, data) cover ``data`` exactly."""
    j = 0
    while j + 3 <= len(data):
        j += 3 + data[j + 2]
    return j == len(data)


def reference_frames(stream: bytes, bids=None, check_mtdata2=False) -> list[tuple[int, int, int, bytes]]:
    """(offset, bid, mid, data) of every frame the framing rule accepts, scanning the whole byte string."""
    out = []
    i, n = 0, len(stream)
    while i < n:
        i = stream.find(b"\xfa", i)
        if i < 0:
            break
        header = 4
        length = stream[i + 3] if i + 3 < n else None
        if bids is not None and length is not None and stream[i + 1] not in bids:
            length = None
        if length == 0xFF:
            length = int.from_bytes(stream[i + 4 : i + 6], "big") if i + 6 <= n else None
            header = 6
            if length is not None and length > xbus.MAX_EXTENDED_LENGTH:
                length = None
        end = i + header + (length or 0) + 1
        if length is None or end > n or sum(stream[i + 1 : end]) % 256:
            i += 1
            continue
        if check_mtdata2 and stream[i + 2] == 0x36 and not _tiles(stream[i + header : end - 1]):
            i += 1
            continue
        out.append((i, stream[i + 1], stream[i + 2], stream[i + header : end - 1]))
        i = end
    return out


def _random_mtdata2(rng: random.Random) -> bytes:
    packets = [(Xdi.PACKET_COUNTER, rng.randrange(65536)), (Xdi.SAMPLE_TIME_FINE, rng.randrange(1 << 32))]
    for key in rng.sample([Xdi.ACCELERATION, Xdi.RATE_OF_TURN, Xdi.TEMPERATURE, Xdi.DELTA_Q], rng.randint(1, 4)):
        p = rng.choice(list(Precision))
        packets.append((key | p, [rng.uniform(-100, 100) for _ in range(xbus.FLOAT_XDI_COUNT[key])]))
    if rng.random() < 0.3:
        packets.append((0x7700 | rng.randrange(256), bytes(rng.randrange(256) for _ in range(rng.randrange(20)))))
    rng.shuffle(packets)
    return xbus.build_message(xbus.Mid.MT_DATA2, xbus.encode_mtdata2(packets))


def _random_frame(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.5:
        return _random_mtdata2(rng)
    size = rng.randint(255, 700) if r < 0.55 else rng.randint(0, 60)
    bid = 0xFF if rng.random() < 0.9 else rng.randrange(256)
    return xbus.build_message(rng.randrange(256), rng.randbytes(size), bid)


def _garbage(rng: random.Random) -> bytes:
    n = rng.randint(1, 300)
    rich = rng.random() < 0.5  # half of the garbage is full of preambles and 0xFF (extended-length marks)
    return bytes(0xFA if rich and rng.random() < 0.1 else 0xFF if rich and rng.random() < 0.05 else rng.randrange(256)
                 for _ in range(n))


@dataclass
class FuzzResult:
    bytes_in: int = 0
    frames_inserted: int = 0
    frames_recovered: int = 0
    shadowed: int = 0
    corrupted_inserted: int = 0
    accepted: int = 0
    format_errors: int = 0
    checksum_errors: int = 0
    discarded_bytes: int = 0
    failures: list = field(default_factory=list)


def run_fuzz(n_bytes: int, seed: int = 0, bids=None, check_mtdata2=False) -> FuzzResult:
    """Fuzz ``XbusParser(bids, check_mtdata2)``; frames that filter rejects (other BIDs, random bytes sent as
    MTData2) then count as garbage."""
    rng = random.Random(seed)
    res = FuzzResult()
    stream = bytearray()
    valid_at: dict[int, bytes] = {}  # offset -> inserted valid frame
    corrupted_at: list[int] = []
    while len(stream) < n_bytes:
        r = rng.random()
        if r < 0.55:
            frame = _random_frame(rng)
            header = 6 if frame[3] == 0xFF else 4
            if (bids is None or frame[1] in bids) and not (
                check_mtdata2 and frame[2] == 0x36 and not _tiles(frame[header:-1])
            ):
                valid_at[len(stream)] = frame
            stream += frame
        elif r < 0.75:
            stream += _garbage(rng)
        elif r < 0.9:  # bit flips: a frame that must not be accepted as it was
            frame = bytearray(_random_frame(rng))
            for _ in range(rng.randint(1, 3)):
                frame[rng.randrange(1, len(frame))] ^= rng.randrange(1, 256)
            corrupted_at.append(len(stream))
            stream += frame
        else:  # truncated frame
            frame = _random_frame(rng)
            stream += frame[: rng.randrange(1, len(frame))]
    stream = bytes(stream)
    res.bytes_in = len(stream)
    res.frames_inserted = len(valid_at)
    res.corrupted_inserted = len(corrupted_at)

    parser = xbus.XbusParser(bids, check_mtdata2)
    got: list[xbus.Message] = []
    pos = 0
    while pos < len(stream):
        step = rng.choice((1, 7, 64, 300, 4096))
        got += parser.feed(stream[pos : pos + step])
        pos += step
    got += parser.flush()  # end of stream: the pending candidates are resolved as the framing rule says
    for msg in got:
        if msg.mid == xbus.Mid.MT_DATA2:
            try:
                xbus.decode_mtdata2(msg.data)
            except xbus.XbusFormatError:
                res.format_errors += 1

    expected = reference_frames(stream, bids, check_mtdata2)
    res.accepted = len(got)
    if [(b, m, d) for _, b, m, d in expected] != [(m.bid, m.mid, m.data) for m in got]:
        res.failures.append("streaming output differs from the framing rule applied to the whole stream")
    accepted_at = {off: off + len(xbus.build_message(m, d, b)) for off, b, m, d in expected}
    for off, frame in valid_at.items():
        if off in accepted_at and accepted_at[off] == off + len(frame):
            res.frames_recovered += 1
        elif any(a < off < e for a, e in accepted_at.items()):
            res.shadowed += 1
        else:
            res.failures.append(f"valid frame at byte {off} lost")
    for off in corrupted_at:
        if off in accepted_at and stream[off + 1 : accepted_at[off]] and sum(stream[off + 1 : accepted_at[off]]) % 256:
            res.failures.append(f"corrupted frame at byte {off} accepted")
    res.checksum_errors = parser.checksum_errors
    res.discarded_bytes = parser.discarded_bytes
    if parser.discarded_bytes + sum(len(m.to_bytes()) for m in got) + parser.pending != len(stream):
        res.failures.append("byte accounting does not add up")
    return res


@pytest.mark.parametrize("bids, check", [(None, False), ({0xFF}, True)])
def test_fuzz_parser_recovers_every_valid_frame(bids, check):
    res = run_fuzz(200_000, seed=1, bids=bids, check_mtdata2=check)
    assert not res.failures, res.failures[:5]
    assert res.frames_inserted > 1000 and res.corrupted_inserted > 300
    assert res.frames_recovered + res.shadowed == res.frames_inserted
    # garbage (or a truncated frame) forms a checksum-valid frame over a following frame's start about once
    # per 256 candidates; the filters cut that (10^6 bytes: 1.1 % unfiltered; see benchmarks/README_imu.md)
    assert res.shadowed <= (0.04 if bids is None else 0.005) * res.frames_inserted
    assert res.checksum_errors >= res.corrupted_inserted // 2


def test_pure_noise_yields_only_frames_found_in_it():
    rng = random.Random(7)
    noise = bytes(rng.choice((0xFA, 0xFF, rng.randrange(256))) for _ in range(100_000))
    parser = xbus.XbusParser()
    got = parser.feed(noise)
    expected = reference_frames(noise)
    # the parser may still wait for the tail of a long candidate at the end; everything before must agree
    assert [(m.bid, m.mid, m.data) for m in got] == [(b, m, d) for _, b, m, d in expected][: len(got)]
    assert len(expected) - len(got) <= 3 and parser.checksum_errors > 100
    for off, *_ in expected[: len(got)]:
        assert noise[off] == 0xFA
