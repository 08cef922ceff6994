# A real bench: an Xsens MTi on USB serial and the turntable motor on an ODrive over SocketCAN.
# Options under imu/table are the driver's constructor arguments (benchctl check lists the known ones on a typo).
format: benchctl-station/1
id: bench-1
description: "Lab 2, turntable with ODrive S1, direct drive"
site:
  gravity: 9.8155          # m/s^2, local gravity
  latitude_deg: 55.7
  shaft_azimuth_deg: 12.0  # degrees clockwise from North of the shaft axis s1
imu:
  driver: xsens-serial
  port: /dev/serial/by-id/usb-Xsens_MTi_USB_Converter-if00-port0
  baudrate: 921600         # optional: without it the driver finds the MTi's rate; it switches to the lowest Xbus
                           # rate that carries the procedure's sample rate (switch_baudrate: false to refuse instead)
table:
  driver: odrive-can
  interface: socketcan
  channel: can0
  node: 0
  gear_ratio: 1.0
