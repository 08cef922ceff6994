# The first must-show of issue 18: an end-of-line spec a 100 Hz MEMS IMU (white noise 1e-4 per sqrt(Hz),
# 1e-3 per sample: the seed paper's noise) meets on a table of 8 rad/s and 1 rad/s^2.
format: benchctl-plan-spec/1
name: eol-issue18
noise: {accelerometer: 1e-4 m/s^2/sqrt(Hz), gyroscope: 1e-4 rad/s/sqrt(Hz)}
targets:
  accelerometer: {scale: 1.0e-6, misalignment: 3.0e-6 rad, bias: 8.0e-6 m/s^2}
  gyroscope: {scale: 2.0e-6, misalignment: 2.0e-6 rad, bias: 6.0e-6 rad/s}
bench: {max_rate: 8 rad/s, max_accel: 1 rad/s^2, remount: 60 s, settle: 2 s, sample_rate: 100 Hz}
