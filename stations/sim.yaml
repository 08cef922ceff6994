# The simulated station (what `benchctl run` uses without --station): the emulated MTi (Xbus on a pty) and the
# emulated ODrive (CAN Simple on a python-can virtual bus) behind the real drivers, on a virtual clock.
format: benchctl-station/1
id: sim
simulated:
  speed: 50          # virtual seconds per wall second (--realtime: 1)
  seed: 1            # true sensor errors, fixture errors and noise
  grade: mems        # mems | tactical
