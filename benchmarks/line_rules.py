"""The control charts' run rules and the station self-check by simulation: thresholds, false-alarm rates and the
time an ageing station takes to be flagged.

    .venv/bin/python benchmarks/line_rules.py            # about 1 min of one core

1. The rules' thresholds (benchctl.control_rules) for the baselines used: a chart at the Western Electric rate
   (each rule 0.27 % per result) and the self-check (24 parameters at once, 1 % per calibration).
2. What plain 3-sigma limits from a baseline of m results let out, computed and simulated, beside the rules'.
3. A station's fleet chart as tests/test_results_cli.py has it (23 in-control parameters, baseline 12, 12
   judged results): how many signals in all, over 2000 simulated stations.
4. The self-check of an in-control station (reference IMU, baseline 5, 5 judged): the share of calibrations
   flagged, per judged calibration, beside the stated 1 %; then an ageing station (two parameters moving by
   their 1-sigma x rate per calibration after the baseline): calibrations until it is flagged.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from benchctl.control import control_table, self_check  # noqa: E402
from benchctl.control_rules import RULES, WESTERN_ELECTRIC_A, rule_probability, rule_set  # noqa: E402
from test_control_rules import SIGMA, reference_history  # noqa: E402  (the tests' reference IMU)


def thresholds() -> None:
    print("1. thresholds: beyond k1 sigma, 2 of 3 beyond k2, 4 of 5 beyond k3, a run of L, a trend of T")
    print("| baseline | sigma | rate per rule | k1 | k2 | k3 | L | T |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    family = 0.01 / (len(RULES) * 24)
    for m, floored, a in ((0, False, WESTERN_ELECTRIC_A), (12, False, WESTERN_ELECTRIC_A),
                          (20, False, WESTERN_ELECTRIC_A), (50, False, WESTERN_ELECTRIC_A), (0, False, family),
                          (5, True, family), (10, True, family), (20, False, family)):
        r = rule_set(a, m, floored)
        what = "known" if m == 0 else ("moving range, floored" if floored else "moving range")
        print(f"| {m or 'known'} | {what} | {a:.3g} | {r.k1:.2f} | {r.k2:.2f} | {r.k3:.2f} | {r.run} | {r.trend} |")


def plain_limits(rng) -> None:
    print("\n2. an in-control result beyond centre +- 3 sigma (sigma = mean moving range / 1.128 of the baseline)")
    print("| baseline | computed | simulated (40 000 series) | the rules' beyond-k1 (computed) |")
    print("|---:|---:|---:|---:|")
    for m in (5, 12, 20, 50):
        x = rng.standard_normal((m + 1, 40000))
        centre = x[:m].mean(0)
        sigma = np.mean(np.abs(np.diff(x[:m], axis=0)), axis=0) / 1.128
        simulated = np.mean(np.abs(x[m] - centre) > 3 * sigma)
        rules = rule_set(WESTERN_ELECTRIC_A, m)
        print(f"| {m} | {rule_probability('beyond', 3.0, m):.4f} | {simulated:.4f} | "
              f"{rule_probability('beyond', rules.k1, m):.4f} (k1 = {rules.k1:.2f}) |")


def fleet_null(rng, n_stations: int = 2000) -> None:
    print(f"\n3. the chart test's station: 23 in-control parameters, baseline 12, 12 judged ({n_stations} stations)")
    beyond, any_rule = [], []
    for _ in range(n_stations):
        x = rng.standard_normal((24, 23))
        series = control_table([f"p{j}" for j in range(23)], [None] * 24, x, 12)
        beyond.append(sum("beyond" in v for s in series for v in s.signals.values()))
        any_rule.append(sum(len(s.signals) for s in series))
    for name, counts in (("results beyond the limits", beyond), ("results at which any rule signals", any_rule)):
        c = np.array(counts)
        tail = " ".join(f"P(>{k})={np.mean(c > k):.4f}" for k in (2, 3, 5, 8, 10))
        print(f"- {name}: mean {c.mean():.2f} (union bound {23 * 12 * (1 if name.startswith('results b') else 5) * WESTERN_ELECTRIC_A:.2f}); {tail}")


def self_check_rates(n_histories: int) -> None:
    print(f"\n4. self-check, false_alarm 0.01, baseline 5, the reference scattered by its solver's sigma "
          f"({n_histories} in-control histories)")
    rng = np.random.default_rng(5)
    now = _dt.datetime(2027, 1, 1, tzinfo=_dt.timezone.utc)
    flagged = np.zeros(5, int)
    for _ in range(n_histories):
        check = self_check(reference_history(rng, 10), "REF", 1e9, baseline=5, now=now)
        signalled = {i for f in check["flagged"] for i in f["signalled"]}
        flagged += [5 + j in signalled for j in range(5)]
    print("| judged calibration | 1st | 2nd | 3rd | 4th | 5th |")
    print("|---|---:|---:|---:|---:|---:|")
    print("| share at which a rule signals | " + " | ".join(f"{n / n_histories:.4f}" for n in flagged) + " |")
    print("(each at most 0.01 by design: the union bound over 24 parameters and 5 rules; the later ones have more "
          "rules active)")
    print("\nageing after the baseline: accelerometer x scale and gyro xy misalignment move by rate x their sigma "
          "per calibration (200 histories each)")
    print("| rate (sigma per calibration) | median | 90 % | 99 % | never in 25 |")
    print("|---:|---:|---:|---:|---:|")
    aged = {"accelerometer.scale_x", "gyroscope.misalign_xy"}
    for rate in (0.5, 1.0, 2.0):
        delays = []
        for seed in range(200):
            def ageing(i, rate=rate):
                k = max(0, i - 4)
                return {("S_f", (0, 0)): rate * k * SIGMA["S_f"], ("S_w", (0, 1)): rate * k * SIGMA["S_w"]}
            check = self_check(reference_history(np.random.default_rng(seed), 30, ageing), "REF", 1e9, baseline=5,
                               now=now)
            first = [f["first_index"] - 4 for f in check["flagged"] if f["parameter"] in aged]
            delays.append(min(first) if first else 99)
        d = np.array(delays)
        print(f"| {rate:g} | {np.median(d):g} | {np.quantile(d, 0.9):g} | {np.quantile(d, 0.99):g} | "
              f"{np.mean(d > 25):.3f} |")
    print("(calibrations after the ageing starts until the first signal; 1 = the first aged calibration)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--histories", type=int, default=4000, help="in-control self-check histories")
    args = p.parse_args(argv)
    t0 = time.process_time()
    rng = np.random.default_rng(2026)
    thresholds()
    plain_limits(rng)
    fleet_null(rng)
    self_check_rates(args.histories)
    print(f"\n{time.process_time() - t0:.0f} s of CPU")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
