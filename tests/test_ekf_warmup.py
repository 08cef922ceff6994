"""The EKF's numba compile moved ahead of the first solve (issue 15 item 4, benchctl/calib/ekf_warmup.py)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_PROBE = """
import sys
from benchctl.calib import ekf, ekf_warmup
from benchctl.calib.ekf import solve_ekf
from benchctl.procedure import load_procedure
from benchctl.recording import read_recording, write_recording
from benchctl.simulate import simulate_procedure

ekf_warmup.warm()
assert ekf_warmup.cache_is_warm(), "the warm-up left no cached kernel"
after_warmup = list(ekf._run_blocks.signatures)
rec, _ = simulate_procedure(load_procedure(sys.argv[1]), seed=2)
write_recording(sys.argv[2], rec.meta, rec.t, rec.accel, rec.gyro, rec.segments, extra=rec.extra)
solve_ekf(read_recording(sys.argv[2]))
print(len(after_warmup), len(ekf._run_blocks.signatures))
"""


def test_the_warmup_compiles_exactly_what_a_real_solve_runs(tmp_path):
    """A fresh process: after the warm-up, the EKF solve of a real recording read from disk needs no
    specialisation of its own (the warm-up's array types are a real solve's), so it compiles nothing."""
    out = subprocess.run([sys.executable, "-c", _PROBE, str(ROOT / "procedures" / "paper-T40.yaml"),
                          str(tmp_path / "run")], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    warmed, solved = (int(x) for x in out.stdout.split()[-2:])
    assert warmed == 1 and solved == 1


def test_a_warmup_past_its_time_is_stopped():
    from benchctl.calib.ekf_warmup import wait

    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    t0 = time.monotonic()
    wait(child, timeout_s=0.5)
    assert child.returncode is not None and time.monotonic() - t0 < 60
    wait(None)  # no warm-up started: nothing to wait for
