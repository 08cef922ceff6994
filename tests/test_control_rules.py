"""Run rules of the control charts (benchctl.control_rules) and the station self-check built on them: each rule
signals an in-control series at the rate its threshold was set for (a simulation of whole series through
``control_series``, baseline and all, against the computed probability), each rule fires on its pattern, the
self-check holds an in-control station to its stated false-alarm rate per calibration and flags an ageing one."""

from __future__ import annotations

import datetime as _dt
import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import norm

from benchctl.control import control_table, self_check, self_check_rate
from benchctl.control_rules import WESTERN_ELECTRIC_A, rule_probability, rule_set, signals


def test_known_limits_at_the_three_sigma_rate_are_the_western_electric_rules():
    rules = rule_set(WESTERN_ELECTRIC_A, 0)
    assert rules.k1 == pytest.approx(norm.isf(WESTERN_ELECTRIC_A / 2), abs=1e-3)  # 3.00
    # 2 of 3: per side q (1 - (1 - q)^2) = a / 2 with q = P(z > k2)
    q = norm.sf(rules.k2)
    assert 2 * q * (1 - (1 - q) ** 2) == pytest.approx(WESTERN_ELECTRIC_A, rel=1e-3)
    assert (round(rules.k1, 2), round(rules.k2, 2), round(rules.k3, 2)) == (3.0, 1.94, 1.08)
    assert (rules.run, rules.trend) == (10, 7)  # 2 / 2^10 <= a < 2 / 2^9; 2 / 7! <= a < 2 / 6!


@pytest.mark.parametrize("m, floored", [(12, False), (5, True)])
def test_each_rule_signals_an_in_control_series_at_its_computed_rate(m, floored):
    """3000 in-control series (the baseline drawn with them): every rule's rate at a judged result with full
    windows agrees with its computed probability within 4 binomial sigma; the thresholds of known limits would
    signal up to 1.9 times as often (they ignore the baseline's own error)."""
    a = 0.05
    rules = rule_set(a, m, floored)
    judged = max(rules.run, 5)
    rng = np.random.default_rng(2026)
    n_series = 3000
    counts = dict.fromkeys(("beyond", "2of3", "4of5", "run", "trend"), 0)
    x = rng.standard_normal((m + judged, n_series))  # one series per column, each with its own baseline
    for series in control_table([f"p{j}" for j in range(n_series)], [None] * len(x), x, m,
                                np.full(n_series, 1.0 if floored else 0.0), a):
        for rule in series.signals.get(len(x) - 1, []):
            counts[rule] += 1
    for rule, threshold in (("beyond", rules.k1), ("2of3", rules.k2), ("4of5", rules.k3), ("run", rules.run),
                            ("trend", rules.trend)):
        p = rule_probability(rule, threshold, m, floored)
        assert p <= a * 1.001
        tolerance = 4 * math.sqrt(n_series * p * (1 - p))
        assert abs(counts[rule] - n_series * p) <= tolerance, (rule, counts[rule], n_series * p)
    assert rule_probability("beyond", rule_set(a, 0).k1, 12) > 1.7 * a  # what the test would catch


def test_each_rule_fires_on_its_pattern_and_not_on_a_near_miss():
    rules = rule_set(WESTERN_ELECTRIC_A, 0)  # 3.00, 1.94, 1.08, run 10, trend 7
    base = [0.0] * 5

    def fired(judged):
        return signals(base + judged, 0.0, 1.0, len(base), rules).get(len(base) + len(judged) - 1, [])

    assert fired([3.1]) == ["beyond"] and fired([-3.1]) == ["beyond"] and fired([2.9]) == []
    assert fired([2.0, -0.5, 2.0]) == ["2of3"] and fired([2.0, -0.5, -2.0]) == []  # same side only
    assert fired([1.2, 1.2, -0.1, 1.2, 1.2]) == ["4of5"] and fired([1.2, 1.2, -0.1, 1.0, 1.2]) == []
    assert "run" in fired([0.3] * 10) and "run" not in fired([0.3] * 9 + [-0.1])
    assert fired([-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9]) == ["trend"]
    assert fired([-0.9, -0.6, -0.3, 0.0, 0.3, 0.3, 0.9]) == []  # a tie breaks the trend
    # the first judged result has no window of three yet: one point beyond 2 sigma is not a 2-of-3 signal
    assert signals([0.0, 2.5, 2.5, 2.5], 0.0, 1.0, 3, rules) == {}


# ---------------------------------------------------------------------------------------------- self-check
SIGMA = {"S_f": 40e-6, "b_f": 2e-4, "S_w": 30e-6, "b_w": 1e-5}  # the solver's 1-sigma (SI units)


def reference_history(rng, n: int, drift=None, start=_dt.datetime(2026, 1, 5, tzinfo=_dt.timezone.utc)):
    """``n`` weekly calibrations of one reference IMU, each scattered by the solver's own sigma; ``drift(i)``:
    what the station's ageing adds to the i-th ({name: (index, per-calibration change)})."""
    truth = {"S_f": np.eye(3) + 1e-3, "b_f": np.array([0.02, -0.01, 0.03]), "S_w": np.eye(3) - 5e-4,
             "b_w": np.array([1e-3, 2e-3, -1e-3])}
    rows = []
    for i in range(n):
        values = {k: v + SIGMA[k] * rng.standard_normal(v.shape) for k, v in truth.items()}
        for (name, index), value in (drift(i) if drift else {}).items():
            values[name][index] += value
        cal = SimpleNamespace(**values, **{k + "_std": np.full(v.shape, SIGMA[k]) for k, v in truth.items()})
        rows.append(SimpleNamespace(dut_serial="REF", calibration=cal,
                                    created_at=(start + _dt.timedelta(days=7 * i)).isoformat()))
    return rows


def test_self_check_holds_an_in_control_station_to_its_stated_false_alarm_rate():
    """400 in-control histories (5 calibrations of baseline, 5 judged so that every rule but the run is
    active): the share whose 5th judged calibration raises a signal is at most the stated rate (here 10 %, for
    a fast test) within 3 binomial sigma; thresholds of known limits would flag 2.7 times as many."""
    alpha, n_hist = 0.10, 400
    rng = np.random.default_rng(11)
    flagged_last = 0
    now = _dt.datetime(2026, 3, 12, tzinfo=_dt.timezone.utc)
    for _ in range(n_hist):
        check = self_check(reference_history(rng, 10), "REF", every_days=7, baseline=5, false_alarm=alpha, now=now)
        assert check["judged"] == 5 and not check["overdue"]
        flagged_last += any(f["latest"] for f in check["flagged"])
    assert flagged_last <= alpha * n_hist + 3 * math.sqrt(alpha * n_hist), flagged_last
    a = self_check_rate(alpha)
    naive = rule_set(a, 0)
    assert sum(rule_probability(rule, t, 5, True) for rule, t in (("beyond", naive.k1), ("2of3", naive.k2),
                                                                   ("4of5", naive.k3))) * 24 > 2.5 * alpha


def test_self_check_flags_an_ageing_station_and_keeps_the_flag():
    """The station ages after the baseline: accelerometer x scale and the gyro xy misalignment move by their
    calibrations' 1-sigma every calibration. It is flagged by the parameters that age within 6 aged
    calibrations (a simulation of 200 such histories: median 4, 99th percentile 6; benchmarks/line_rules.py),
    and stays flagged after a calibration that happens to fall back inside the limits."""
    rng = np.random.default_rng(3)

    def ageing(i):
        k = max(0, i - 4)  # the 6th calibration is the first one aged
        return {("S_f", (0, 0)): k * SIGMA["S_f"], ("S_w", (0, 1)): k * SIGMA["S_w"]}

    rows = reference_history(rng, 14, ageing)
    now = _dt.datetime(2026, 4, 10, tzinfo=_dt.timezone.utc)
    check = self_check(rows, "REF", every_days=7, baseline=5, now=now)
    assert not check["in_control"] and check["flagged"], check
    aged = {"accelerometer.scale_x", "gyroscope.misalign_xy"}
    assert aged <= {f["parameter"] for f in check["flagged"]}
    first = check["flagged"][0]
    assert first["parameter"] in aged and first["first_index"] <= 4 + 6, first
    assert check["out_of_control_since"] == check["flagged"][0]["first"]
    # the same history with the last calibration back at the baseline's centre: still out of control
    back = rows[:-1] + reference_history(np.random.default_rng(4), 14)[-1:]
    again = self_check(back, "REF", every_days=7, baseline=5, now=now)
    assert not again["in_control"] and again["out_of_control_since"] == check["out_of_control_since"]
    # set again after the repair: the limits from the results since then, nothing judged yet
    repaired = self_check(rows[9:], "REF", every_days=7, baseline=5, now=now)
    assert repaired["in_control"] and repaired["judged"] == 0
    # overdue: the last calibration is more than a week old
    late = self_check(rows, "REF", every_days=7, baseline=5, now=now + _dt.timedelta(days=30))
    assert late["overdue"] and not late["in_control"]
