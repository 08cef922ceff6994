"""The truth model."""

import numpy as np
import pytest

from sim import physics


def test_at_rest_the_ideal_imu_reads_gravity_and_earth_rate():
    site = physics.Site(earth_rate=True, latitude_deg=45.0, tilt_rad=0.01)
    C = physics.random_fixture_error(np.random.default_rng(0)) @ physics.nominal_mounting("-y")
    f, w = physics.true_signals(site, C, np.linspace(0, 6, 7), np.zeros(7), np.zeros(7))
    assert np.allclose(np.linalg.norm(f, axis=1), 9.81)
    assert np.allclose(np.linalg.norm(w, axis=1), physics.EARTH_RATE_RAD_S)


def test_spin_rate_appears_along_the_shaft_axis():
    C = physics.nominal_mounting("+z")
    f, w = physics.true_signals(physics.Site(), C, np.array([0.3]), np.array([2.0]), np.array([0.0]))
    assert np.allclose(w[0], [0, 0, 2.0])
    # right-handed: turning +theta about s1 turns gravity (seen in z) about -e1
    f2, _ = physics.true_signals(physics.Site(), C, np.array([0.3 + 1e-6]), np.array([2.0]), np.array([0.0]))
    assert np.cross(f[0], f2[0]) @ w[0] < 0


def test_lever_arm_centripetal():
    r = np.array([0.05, 0.0, 0.0])
    f0, _ = physics.true_signals(physics.Site(), np.eye(3), np.zeros(1), np.array([0.0]), np.zeros(1))
    f1, _ = physics.true_signals(physics.Site(), physics.nominal_mounting("+z"), np.zeros(1), np.array([3.0]),
                                 np.zeros(1), lever_arm_m=r)
    f1b, _ = physics.true_signals(physics.Site(), physics.nominal_mounting("+z"), np.zeros(1), np.zeros(1),
                                  np.zeros(1))
    assert np.allclose(f1 - f1b, -9.0 * r)  # -w^2 r_perp, r is across the z shaft


def test_ramps_respect_the_acceleration_limit():
    shaft = physics.ShaftTrajectory()
    t_reach = shaft.command_rate(1.0, 2.0, 0.5)
    assert t_reach == pytest.approx(5.0)
    t = np.linspace(0, 10, 1001)
    _, rate, accel = shaft.state(t)
    assert np.max(np.abs(np.diff(rate) / np.diff(t))) <= 0.5 + 1e-9
    assert rate[-1] == 2.0 and np.all(rate[t < 1.0] == 0)


def test_simulation_is_deterministic_for_a_seed():
    plan = [physics.MountingPlan("+x", (physics.StopPlan(2), physics.SpinPlan(2.0, 4)))]
    runs = [physics.simulate_plan(plan, physics.SensorErrors(), physics.Site(), 100.0, np.random.default_rng(7))
            for _ in range(2)]
    assert np.array_equal(runs[0].accel, runs[1].accel) and np.array_equal(runs[0].gyro, runs[1].gyro)
