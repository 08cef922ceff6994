"""The Monte Carlo verification of a plan: simulated and solved runs meet the targets within their sampling error,
miss them when the IMU is noisier than planned, and give the same trials on a Dask cluster as on local cores."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchctl.cli import main
from benchctl.planner.spec import load_spec
from benchctl.planner.verify import monte_carlo, target_statistic
from benchctl.procedure import load_procedure
from benchctl.calib.crlb import crlb_for_procedure

from test_plan_spec import ISSUE_SPEC, write

# the issue's spec with every target five times looser: a plan of about a minute of recording, fast to simulate
QUICK_SPEC = (ISSUE_SPEC.replace("scale: 1.0e-6, misalignment: 3.0e-6 rad, bias: 8.0e-6 m/s^2",
                                 "scale: 5.0e-6, misalignment: 1.5e-5 rad, bias: 4.0e-5 m/s^2")
              .replace("scale: 2.0e-6, misalignment: 2.0e-6 rad, bias: 6.0e-6 rad/s",
                       "scale: 1.0e-5, misalignment: 1.0e-5 rad, bias: 3.0e-5 rad/s"))
TRIALS = 12


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """The quick spec planned and verified through the command line (12 trials on two local processes)."""
    d = tmp_path_factory.mktemp("quick")
    spec_path, out = write(d, QUICK_SPEC, "quick.yaml"), d / "quick-planned.yaml"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["plan", str(spec_path), "--out", str(out), "--verify", str(TRIALS), "--jobs", "2",
                     "--no-compare", "--json"])
    return code, json.loads(buf.getvalue()), load_spec(spec_path), load_procedure(out)


def test_the_planned_procedure_meets_its_targets_in_a_monte_carlo(quick):
    code, report, spec, proc = quick
    mc = report["monte_carlo"]
    assert code == 0 and mc["ok"] and mc["trials"] == TRIALS and not mc["failures"]
    for t in mc["targets"]:
        assert t["met"]
        # the solver sits near the bound (a 2x worse one would be outside this band)
        assert 0.6 * t["bound"] < t["monte_carlo"] < 1.45 * t["bound"], t


def test_a_noisier_imu_than_planned_misses_the_targets(quick):
    _, report, spec, proc = quick
    sf, sw = spec.noise.per_sample(100.0)
    bound = crlb_for_procedure(proc, sigma_f=sf, sigma_w=sw)
    mc = monte_carlo(proc, spec.targets, 2 * sf, 2 * sw, bound=bound, trials=6, jobs=2, seed0=101)
    assert not mc.ok
    missed = [c for c in mc.checks if not c.met]
    # at twice the noise the J's double: every target the plan meets within 10 % is missed
    tight = [c for c in mc.checks if c.bound > 0.9 * c.target.value]
    assert tight and {c.target.key for c in tight} <= {c.target.key for c in missed}


def test_the_sampling_error_is_that_of_the_mean_square():
    from benchctl.planner.spec import Target

    rng = np.random.default_rng(5)
    errors = [{"gyroscope": {"scale": rng.normal(0, 2e-6, 3)}} for _ in range(4000)]
    J, se = target_statistic(errors, Target("gyroscope", "scale", 1e-6))
    assert J == pytest.approx(2e-6, rel=0.03)
    # for normal errors var(e^2) = 2 sigma^4: se(J^2) = sqrt(2/3) sigma^2 / sqrt(n) per trial of 3 entries
    assert se == pytest.approx(np.sqrt(2 / 3) * 4e-12 / np.sqrt(4000) / (2 * 2e-6), rel=0.1)


def test_dask_cluster_runs_the_same_trials(quick):
    distributed = pytest.importorskip("distributed")
    _, _, spec, proc = quick
    sf, sw = spec.noise.per_sample(100.0)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp://",
                                  host="127.0.0.1", scheduler_port=0, dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        remote = monte_carlo(proc, spec.targets, sf, sw, trials=2, scheduler=cluster.scheduler_address, seed0=7)
    local = monte_carlo(proc, spec.targets, sf, sw, trials=2, jobs=1, seed0=7)
    assert remote.where.startswith("dask tcp://127.0.0.1:") and not remote.failures
    for a, b in zip(remote.checks, local.checks):
        assert a.monte_carlo == pytest.approx(b.monte_carlo, rel=1e-9)


def test_an_unreachable_scheduler_is_a_clear_error(quick):
    from benchctl.errors import InputError

    _, _, spec, proc = quick
    sf, sw = spec.noise.per_sample(100.0)
    with pytest.raises(InputError, match="cannot reach the Dask scheduler"):
        monte_carlo(proc, spec.targets, sf, sw, trials=2, scheduler="tcp://127.0.0.1:1", connect_timeout_s=2)
