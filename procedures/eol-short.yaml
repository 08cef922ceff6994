# Short end-of-line procedure: six mountings (+-x, +-y, +-z), a short stop and spin each, both spin
# directions covered by the flipped mountings; about 3 minutes of bench time plus remounting.
format: benchctl-procedure/1
name: eol-short
description: "End-of-line check: six mountings, 10 s stop and 15 s spin at 30 rpm each"
sample_rate: 100 Hz
site: {gravity: 9.81, earth_rate: false}
defaults: {accel: 2 rad/s^2, settle: 1 s}
mountings:
  - {name: +x, axis: +x, prompt: "x axis along the shaft, pointing away from the motor", steps: [{stop: {duration: 10 s}}, {spin: {rate: 30 rpm, duration: 15 s}}]}
  - {name: -x, axis: -x, prompt: "x axis along the shaft, pointing to the motor", steps: [{stop: {duration: 10 s}}, {spin: {rate: 30 rpm, duration: 15 s}}]}
  - {name: +y, axis: +y, prompt: "y axis along the shaft, pointing away from the motor", steps: [{stop: {duration: 10 s}}, {spin: {rate: 30 rpm, duration: 15 s}}]}
  - {name: -y, axis: -y, prompt: "y axis along the shaft, pointing to the motor", steps: [{stop: {duration: 10 s}}, {spin: {rate: 30 rpm, duration: 15 s}}]}
  - {name: +z, axis: +z, prompt: "z axis along the shaft, pointing away from the motor", steps: [{stop: {duration: 10 s}}, {spin: {rate: 30 rpm, duration: 15 s}}]}
  - {name: -z, axis: -z, prompt: "z axis along the shaft, pointing to the motor", steps: [{stop: {duration: 10 s}}, {spin: {rate: 30 rpm, duration: 15 s}}]}
solve: {methods: [auto], gauge: symmetric}
limits:
  marginal: 0.8
  accelerometer: {scale_error: 0.05, misalignment: 0.05, bias: 0.5 m/s^2}
  gyroscope: {scale_error: 0.05, misalignment: 0.05, bias: 0.05 rad/s}
