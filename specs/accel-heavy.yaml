# An accelerometer-heavy spec: a tight accelerometer calibration (scale 0.4 ppm, misalignment 1.5 urad,
# bias 3e-6 m/s^2, 1-sigma RMS) with loose gyro targets, on the bench of specs/eol-issue18.yaml. (Tighter still,
# scale 0.3 ppm, misalignment 1 urad, bias 2e-6, plans to 58 min of recording: too long a Monte Carlo for a
# shared machine.)
format: benchctl-plan-spec/1
name: accel-heavy
noise: {accelerometer: 1e-4 m/s^2/sqrt(Hz), gyroscope: 1e-4 rad/s/sqrt(Hz)}
targets:
  accelerometer: {scale: 4.0e-7, misalignment: 1.5e-6 rad, bias: 3.0e-6 m/s^2}
  gyroscope: {scale: 2.0e-5, misalignment: 2.0e-5 rad, bias: 3.0e-5 rad/s}
bench: {max_rate: 8 rad/s, max_accel: 1 rad/s^2, remount: 60 s, settle: 2 s, sample_rate: 100 Hz}
