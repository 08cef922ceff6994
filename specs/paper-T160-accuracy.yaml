# The accuracy of the seed paper's own experiment at T = 160 s (procedures/paper-T160.yaml: the Cramer-Rao bound
# of that plan at the paper's noise, which the FFT and ML solvers reach, benchmarks/README.md), as targets, on
# the bench of specs/eol-issue18.yaml (rounded up to three digits). The paper-shaped plan that meets it is the
# paper's own, T = 160 s.
format: benchctl-plan-spec/1
name: paper-T160-accuracy
noise: {accelerometer: 1e-4 m/s^2/sqrt(Hz), gyroscope: 1e-4 rad/s/sqrt(Hz)}
targets:
  accelerometer: {scale: 5.82e-7, misalignment: 1.66e-6 rad, bias: 4.01e-6 m/s^2}
  gyroscope: {scale: 4.27e-6, misalignment: 3.49e-6 rad, bias: 3.23e-6 rad/s}
bench: {max_rate: 8 rad/s, max_accel: 1 rad/s^2, remount: 60 s, settle: 2 s, sample_rate: 100 Hz}
