"""ACME's devices for benchctl, as a third party would ship them.

* ``acme-evb``: the ACME EVB-42 evaluation board, a MEMS IMU streaming text lines
  ``$IMU,<counter>,<t ms>,<ax ay az mg>,<gx gy gz mdps>,<temp degC>*<NMEA checksum>`` at 230 400 baud, 50 to 400
  Hz set with ``ODR <rate>``, ``START``/``STOP``, each answered ``OK``: benchctl's line-serial driver with the
  board's settings fixed (and, through it, its emulator for ``--port sim``).
* ``acme-geared``: an ODrive behind ACME's 10:1 gearbox on CAN node 3.
"""

import math

from drivers.line_serial import LineSerialImu
from drivers.odrive_can import ODriveCanTable

STANDARD_GRAVITY = 9.80665


class AcmeEvbImu(LineSerialImu):
    """The ACME EVB-42 on ``port``; ``serial``: the board's serial number (printed on its label)."""

    BOARD = dict(columns=["counter", "t", "ax", "ay", "az", "gx", "gy", "gz", "temp"], prefix="$IMU,",
                 checksum="nmea", accel_scale=STANDARD_GRAVITY / 1000, gyro_scale=math.pi / 180 / 1000,
                 time_scale=1e-3, time_wrap=2**32, counter_modulus=65536, rates=[50, 100, 200, 400],
                 rate_command="ODR {rate:g}\n", start_command="START\n", stop_command="STOP\n", ack="OK")

    def __init__(self, port: str, baudrate: int = 230400, clock=None, timeout_s: float = 1.0, *,
                 serial: str = "", min_wall_timeout_s: float = 0.25):
        super().__init__(port, baudrate, clock, timeout_s, serial=serial, model="ACME EVB-42",
                         min_wall_timeout_s=min_wall_timeout_s, **self.BOARD)


class AcmeGearedTable(ODriveCanTable):
    """An ODrive driving the table through ACME's 10:1 gearbox, CAN node 3 by default."""

    def __init__(self, *args, node: int = 3, gear_ratio: float = 10.0, **kwargs):
        super().__init__(*args, node=node, gear_ratio=gear_ratio, **kwargs)
