# A bench with a MEMS evaluation board that streams text lines (drivers/line_serial.py) and the ODrive table.
# The board's line format is configuration: here "$IMU,<counter>,<t ms>,<accel mg x3>,<gyro mdps x3>,<temp>*CS".
format: benchctl-station/1
id: bench-evb
imu:
  driver: line-serial
  port: /dev/serial/by-id/usb-ACME_EVB-if00
  baudrate: 230400
  serial: EVB42-0007                 # the board reports no identity: the DUT serial of the results
  columns: [counter, t, ax, ay, az, gx, gy, gz, temp]
  prefix: "$IMU,"
  checksum: nmea                     # "*XX": XOR of the bytes between "$" and "*"
  accel_scale: 0.00980665            # mg -> m/s^2
  gyro_scale: 1.7453292519943296e-05 # mdps -> rad/s
  time_scale: 0.001                  # the t column is in ms ...
  time_wrap: 4294967296              # ... of a u32 that wraps
  counter_modulus: 65536
  rates: [50, 100, 200, 400]
  rate_command: "ODR {rate:g}\n"
  start_command: "START\n"
  stop_command: "STOP\n"
  ack: OK
table:
  driver: odrive-can
  interface: socketcan
  channel: can0
  node: 0
