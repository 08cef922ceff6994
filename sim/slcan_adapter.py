"""An emulated serial CAN adapter (Lawicel / CANable SLCAN) on a pty, bridged to a python-can bus.

The adapter holds the pty master; whoever opens ``adapter.port`` (python-can's ``slcan`` interface, in this or
another process) talks to it as to a USB-serial CAN adapter, and the frames reach every bus on the bridged
python-can channel (typically ``virtual``, where an emulated device listens). Protocol: protocols.md 9.3.
Lines end in CR; the adapter answers CR (OK) or BEL (error), ``z``/``Z`` CR after a transmitted frame, and
forwards bus frames as ``tIIIL<data>`` / ``TIIIIIIIIL<data>`` / ``rIIIL`` / ``RIIIIIIIIL`` lines while open.

Generic on purpose (any device on the bridged bus); it knows nothing of ODrive or CANopen.
"""

from __future__ import annotations

import errno
import os
import pty
import select
import threading
import time
import tty

import can

OK, BELL = b"\r", b"\a"
BITRATE_CODES = {"S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000, "S5": 250_000,
                 "S6": 500_000, "S7": 750_000, "S8": 1_000_000, "S9": 83_300}


def frame_to_line(msg: can.Message) -> bytes:
    """The SLCAN line (with CR) that carries ``msg``."""
    if msg.is_extended_id:
        head = f"{'R' if msg.is_remote_frame else 'T'}{msg.arbitration_id:08X}{msg.dlc:d}"
    else:
        head = f"{'r' if msg.is_remote_frame else 't'}{msg.arbitration_id:03X}{msg.dlc:d}"
    data = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return (head + data).encode("ascii") + OK


def line_to_frame(line: str) -> can.Message:
    """Parse a ``t``/``T``/``r``/``R`` line (without CR); ValueError naming what is wrong."""
    kind = line[:1]
    id_len = 3 if kind in "tr" else 8
    if kind not in ("t", "T", "r", "R") or len(line) < 1 + id_len + 1:
        raise ValueError(f"not an SLCAN frame line: {line!r}")
    arb_id = int(line[1:1 + id_len], 16)
    dlc = int(line[1 + id_len])
    if dlc > 8 or (id_len == 3 and arb_id > 0x7FF):
        raise ValueError(f"SLCAN frame {line!r}: id 0x{arb_id:x} or DLC {dlc} out of range")
    remote = kind in "rR"
    data = b""
    if not remote:
        hexdata = line[2 + id_len:]
        if len(hexdata) != 2 * dlc:
            raise ValueError(f"SLCAN frame {line!r}: DLC {dlc} needs {2 * dlc} hex digits, got {len(hexdata)}")
        data = bytes.fromhex(hexdata)
    return can.Message(arbitration_id=arb_id, is_extended_id=id_len == 8, is_remote_frame=remote, dlc=dlc,
                       data=data)


class SlcanAdapter:
    """SLCAN adapter on a fresh pty; ``port`` is the path to open. ``start()``, then ``close()``."""

    def __init__(self, bus: can.BusABC, version: str = "1013", serial_number: str = "SIM1",
                 write_timeout_s: float = 0.05):
        self.bus = bus
        self.version = version
        self.serial_number = serial_number
        self.write_timeout_s = write_timeout_s
        self._master, self._slave = pty.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self.is_open = False
        self.listen_only = False
        self.bitrate: int | None = None
        self.lines_received = 0
        self.frames_to_bus = 0
        self.frames_to_host = 0
        self.dropped_to_host = 0  # host not reading: frames dropped, as a real adapter's FIFO overflows
        self.errors: list[str] = []
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._notifier: can.Notifier | None = None

    def start(self) -> "SlcanAdapter":
        self._notifier = can.Notifier(self.bus, [self._on_bus_frame], timeout=0.05)
        self._thread = threading.Thread(target=self._serve, name=f"slcan-{self.port}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ host -> adapter
    def _serve(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.05)
            if not ready:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    continue
                if exc.errno == errno.EIO:  # no opener right now
                    time.sleep(0.01)
                    continue
                raise
            buf.extend(chunk)
            while (cut := buf.find(b"\r")) >= 0:
                line = buf[:cut].decode("ascii", "replace").strip("\n")
                del buf[:cut + 1]
                if line:
                    self.lines_received += 1
                    self._write(self._command(line))

    def _command(self, line: str) -> bytes:
        c = line[0]
        if c in "tTrR":
            if not self.is_open or self.listen_only:
                return BELL
            try:
                msg = line_to_frame(line)
            except ValueError as exc:
                self.errors.append(str(exc))
                return BELL
            try:
                self.bus.send(msg)
            except can.CanError as exc:
                self.errors.append(str(exc))
                return BELL
            self.frames_to_bus += 1
            return (b"Z" if msg.is_extended_id else b"z") + OK
        if c in "OL":
            if self.is_open:
                return BELL
            self.is_open, self.listen_only = True, c == "L"
            return OK
        if c == "C":
            self.is_open = False
            return OK
        if line in BITRATE_CODES:
            if self.is_open:
                return BELL
            self.bitrate = BITRATE_CODES[line]
            return OK
        if c == "s" and len(line) == 5:  # BTR0/BTR1 register pair
            return BELL if self.is_open else OK
        if c == "V":
            return f"V{self.version}".encode() + OK
        if c == "N":
            return f"N{self.serial_number}".encode() + OK
        if c == "F":
            return b"F00" + OK
        if line == "Z0":  # timestamps off (we never send them)
            return OK
        return BELL

    # ------------------------------------------------------------------ adapter -> host
    def _on_bus_frame(self, msg: can.Message) -> None:
        if not self.is_open or msg.is_error_frame or msg.is_fd:
            return
        if self._write(frame_to_line(msg)):
            self.frames_to_host += 1
        else:
            self.dropped_to_host += 1

    def _write(self, data: bytes) -> bool:
        """Write one whole line or nothing (a host that stopped reading must not get half a line)."""
        with self._write_lock:
            deadline = time.monotonic() + self.write_timeout_s
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self._master, view)
                    view = view[n:]
                    continue
                except BlockingIOError:
                    pass
                except OSError:
                    return False
                now = time.monotonic()
                if len(view) == len(data) and now > deadline:
                    return False  # nothing written yet: drop the line
                if self._stop.is_set() or now > deadline + 10.0:
                    return False  # closing, or the host stopped reading for good (killed): half a line is left
                # half a line is out: a real adapter's UART finishes the frame however slowly the host reads (a
                # host starved of the CPU for a second must not get half a line and then the next one)
                select.select([], [self._master], [], 0.01)
            return True
