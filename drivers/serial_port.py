"""What every serial-port IMU driver does with its port (``self._ser``, a pyserial port or None; ``self.port``,
its name): close it quietly, refuse to use it closed."""

from __future__ import annotations

import serial

from drivers.base import DriverError


class SerialPortDriver:
    """Mixin of :class:`drivers.xsens_serial.XsensSerialImu` and :class:`drivers.line_serial.LineSerialImu`."""

    _ser = None
    port = ""

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    def _require_open(self):
        if self._ser is None:
            raise DriverError(f"{self.port}: the IMU port is not open (call open() first)")
        return self._ser
