"""Run rules of a control chart (Western Electric / Nelson), each with its threshold set by its false-alarm
probability, so that a chart, or a whole station's set of charts judged at once, keeps a stated false-alarm rate.

A series' first ``m`` results are its baseline: centre ``c`` = their mean, ``sigma`` = their mean moving range /
d2 (d2 = 1.128; at least ``floor`` when one is given). Every later result is *judged* when it arrives, in units
``z = (x - c) / sigma``. The rules, each judged at the newest point (windows of judged points only):

=============  ====================================================================================
``beyond``     ``|z_n| > k1``                                                 (WE 1: beyond 3 sigma)
``2of3``       ``z_n`` and at least one of the 2 before beyond ``k2``, same side  (WE 2: 2 sigma)
``4of5``       ``z_n`` and at least 3 of the 4 before beyond ``k3``, same side    (WE 3: 1 sigma)
``run``        the last ``L`` points on one side of the centre                    (WE 4: 8; Nelson 2: 9)
``trend``      the last ``T`` values strictly rising or falling (baseline values count: the order of
               values of one distribution does not depend on the limits)          (Nelson 3: 6)
=============  ====================================================================================

Each rule's threshold (``k1``, ``k2``, ``k3``; the least ``L``, ``T``) is the one whose probability of signalling
at a point of an in-control series (independent normal results) is ``a``, *marginal over the sampling error of
the baseline*: with m results the centre is off by ``delta ~ N(0, 1/m)`` sigma and the moving-range sigma by a
factor ``r`` (about 25 % spread at m = 12, 60 % at m = 4). Given (delta, r) the judged points are independent
with ``P(z > k) = 1 - Phi(delta + k r)`` and ``P(z < -k) = Phi(delta - k r)``; each rule's probability is a
polynomial in those, averaged over (delta, r) drawn by a seeded simulation of the baseline (its mean and mean
moving range: the exact joint law, no approximation of the moving range's degrees of freedom). With known limits
and ``a = 0.0027`` (the 3-sigma rule's rate) this gives k1 = 3.00, k2 = 1.94, k3 = 1.08, L = 10, T = 7: the
Western Electric rules, each at the same rate.

With a ``floor`` (a reference IMU's calibrations: sigma at least the solver's own 1-sigma), the thresholds
assume that the results scatter by the floor: ``r = max(1, r_baseline)``. A baseline that scatters more than a
scatter of the floor would in 99 % of baselines (:func:`floor_credible`) contradicts that: its own sigma is used,
with the thresholds of an estimated sigma (wider: a sigma from a few results is uncertain).

A station's self-check judges P parameters with R rules at every calibration; ``a = alpha / (R P)`` keeps the
probability that an in-control calibration raises any signal at most ``alpha`` whatever the correlation between
the parameters (the union bound).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

D2 = 1.128  # E[moving range of 2] / sigma for a normal variable
RULES = ("beyond", "2of3", "4of5", "run", "trend")
WESTERN_ELECTRIC_A = 0.0027  # P(|z| > 3) for a normal variable: the rate of every rule on one chart
BASELINE_DRAWS = 20000
CREDIBLE_QUANTILE = 0.99  # a baseline's sigma above this quantile of a floor's scatter rules the floor out


@dataclass(frozen=True)
class RuleSet:
    """Thresholds of the five rules (z units, points) and the per-rule false-alarm probability ``a`` they hold."""

    a: float
    k1: float
    k2: float
    k3: float
    run: int
    trend: int


@lru_cache(maxsize=64)
def baseline_errors(m: int, floored: bool) -> tuple[np.ndarray, np.ndarray]:
    """(delta, r): draws of the centre's error (in sigma) and of the sigma estimate's ratio to the true sigma for
    a baseline of ``m`` results; ``m = 0``: known limits (delta = 0, r = 1)."""
    if m <= 0:
        return np.zeros(1), np.ones(1)
    x = np.random.default_rng(20261215 + m).standard_normal((BASELINE_DRAWS, m))
    delta = x.mean(axis=1)
    r = np.mean(np.abs(np.diff(x, axis=1)), axis=1) / D2 if m >= 2 else np.ones(BASELINE_DRAWS)
    return delta, (np.maximum(r, 1.0) if floored else r)


def floor_credible(sigma: float, floor: float, m: int) -> bool:
    """Whether a baseline of ``m`` results whose moving-range sigma is ``sigma`` can come from results that scatter
    by ``floor``: ``sigma / floor`` under the 99th percentile of that ratio."""
    if floor <= 0:
        return False
    return m < 2 or sigma <= floor * _credible_ratio(m)


@lru_cache(maxsize=64)
def _credible_ratio(m: int) -> float:
    return float(np.quantile(baseline_errors(m, False)[1], CREDIBLE_QUANTILE))


def _beyond(k: float, delta: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P(z > k), P(z < -k) given the baseline's errors."""
    from scipy.special import ndtr

    return ndtr(-(delta + k * r)), ndtr(delta - k * r)


def rule_probability(rule: str, threshold: float, m: int, floored: bool = False) -> float:
    """The probability that ``rule`` with ``threshold`` signals at a point of an in-control series whose limits
    come from a baseline of ``m`` results (0: known limits)."""
    from scipy.special import ndtr  # here: benchctl results list and --help need no scipy

    delta, r = baseline_errors(m, floored)
    if rule == "trend":
        return 2.0 / math.factorial(int(threshold))
    if rule == "run":
        above = ndtr(-delta)
        return float(np.mean(above ** threshold + (1 - above) ** threshold))
    up, down = _beyond(threshold, delta, r)
    if rule == "beyond":
        return float(np.mean(up + down))
    if rule == "2of3":
        return float(np.mean(sum(q * (1 - (1 - q) ** 2) for q in (up, down))))
    if rule == "4of5":
        return float(np.mean(sum(q * (4 * q ** 3 * (1 - q) + q ** 4) for q in (up, down))))
    raise ValueError(f"unknown rule {rule!r}; expected one of {', '.join(RULES)}")


@lru_cache(maxsize=256)
def rule_set(a: float, m: int = 0, floored: bool = False) -> RuleSet:
    """The thresholds whose per-rule false-alarm probability is ``a`` (at most ``a`` for the integer ones), to
    1e-4 in z (brentq on the log of the probability: it falls steadily as the threshold rises)."""
    from scipy.optimize import brentq

    if not 0 < a < 0.5:
        raise ValueError(f"false-alarm probability per rule: expected 0 < a < 0.5, got {a}")
    ks = []
    for rule in ("beyond", "2of3", "4of5"):
        hi = 4.0
        while rule_probability(rule, hi, m, floored) > a:
            hi *= 2
        ks.append(brentq(lambda k: math.log(rule_probability(rule, k, m, floored) / a), 0.0, hi, xtol=1e-4))
    run = math.ceil(brentq(lambda n: math.log(rule_probability("run", n, m, floored) / a), 1.0, 1000.0, xtol=1e-3))
    while rule_probability("run", run, m, floored) > a:  # the integer just above the root (rounding of xtol)
        run += 1
    trend = next(n for n in range(3, 60) if 2.0 / math.factorial(n) <= a)
    return RuleSet(a, *ks, run, trend)


def _window_count(flags: np.ndarray, width: int, first: int) -> np.ndarray:
    """How many of ``flags[n - width + 1 .. n]`` (along axis 0) are true, for every n; -1 where that window
    starts before ``first``."""
    total = np.cumsum(flags, axis=0, dtype=int)
    count = total.copy()
    count[width:] -= total[:-width]
    count[:first + width - 1] = -1
    return count


def signal_table(values, centre, sigma, first: int, rules: RuleSet) -> np.ndarray:
    """Whether each rule signals at each result: a boolean array (rule as in RULES, result, parameter) for
    ``values`` of shape (results, parameters) (oldest first) with each parameter's ``centre`` and ``sigma``;
    only the judged results (index >= ``first``) can signal."""
    x = np.asarray(values, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(np.asarray(sigma) > 0, (x - centre) / sigma, np.sign(x - centre) * np.inf)
    z = np.nan_to_num(z, nan=0.0)
    table = np.zeros((len(RULES),) + x.shape, bool)
    table[0] = np.abs(z) > rules.k1
    for row, k, need, width in ((1, rules.k2, 2, 3), (2, rules.k3, 4, 5)):
        for side in (1, -1):
            beyond = side * z > k
            table[row] |= beyond & (_window_count(beyond, width, first) >= need)
    table[3] = ((_window_count(z > 0, rules.run, first) == rules.run)
                | (_window_count(z < 0, rules.run, first) == rules.run))
    steps = np.diff(x, axis=0, prepend=np.nan)  # steps[n] = x[n] - x[n-1]: the trend may reach into the baseline
    table[4] = ((_window_count(steps > 0, rules.trend - 1, 1) == rules.trend - 1)
                | (_window_count(steps < 0, rules.trend - 1, 1) == rules.trend - 1))
    table[:, :first] = False
    return table


def signals(values, centre: float, sigma: float, first: int, rules: RuleSet) -> dict[int, list[str]]:
    """{index: [rules]} for every judged result (index >= ``first``) of one series at which a rule signals."""
    table = signal_table(np.asarray(values, float)[:, None], centre, sigma, first, rules)[:, :, 0]
    return {int(n): [rule for rule, fired in zip(RULES, table[:, n]) if fired] for n in np.flatnonzero(table.any(0))}
