# The experiment of Bolotin & Savin (paper-notes.md, section 5): three mountings, one IMU axis roughly along
# the horizontal shaft in each; in each mounting a stop, a spin at 2 rad/s and a stop, each T = 80 s; 100 Hz.
format: benchctl-procedure/1
name: paper-T80
description: "Seed-paper experiment, T = 80 s per stop and spin, three mountings"
sample_rate: 100 Hz
site: {gravity: 9.81, latitude_deg: 55.7, shaft_azimuth_deg: 0.0, earth_rate: false}
defaults:
  accel: 1 rad/s^2        # table acceleration limit for ramps
  settle: 2 s             # wait after the rate is reached (or the table is at rest) before a segment starts
mountings:
  - name: x-along-shaft
    axis: +x
    prompt: "Fix the IMU with its x axis along the shaft (label side facing you), then confirm."
    steps:
      - stop: {duration: 80 s}
      - spin: {rate: 2 rad/s, duration: 80 s}
      - stop: {duration: 80 s}
  - name: y-along-shaft
    axis: +y
    prompt: "Fix the IMU with its y axis along the shaft, then confirm."
    steps:
      - stop: {duration: 80 s}
      - spin: {rate: 2 rad/s, duration: 80 s}
      - stop: {duration: 80 s}
  - name: z-along-shaft
    axis: +z
    prompt: "Fix the IMU with its z axis along the shaft, then confirm."
    steps:
      - stop: {duration: 80 s}
      - spin: {rate: 2 rad/s, duration: 80 s}
      - stop: {duration: 80 s}
solve:
  methods: [auto, fft, ekf]   # the first gives the verdict; fft and ekf are the paper's two methods, kept for comparison
  gauge: symmetric
limits:
  # acceptance limits on the calibrated result; marginal = within the last 'marginal' fraction of the limit
  marginal: 0.8
  accelerometer:
    scale_error: 0.05          # |S_ii - 1|, dimensionless
    misalignment: 0.05         # |S_ij|, rad
    bias: 0.5 m/s^2
    bias_std: 1e-3 m/s^2
  gyroscope:
    scale_error: 0.05
    misalignment: 0.05
    bias: 0.05 rad/s
    bias_std: 1e-4 rad/s
  residual:
    accel_rms: 0.01 m/s^2
    gyro_rms: 0.01 rad/s
