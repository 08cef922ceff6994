"""Monte Carlo verification of a planned procedure: simulate it, solve it, and compare the J's with the targets.

Each trial simulates the procedure through the truth model (``benchctl.simulate.simulate_procedure``: a fresh
MEMS-grade truth, fixture errors, start angles and noise from its seed, at the noise the plan was made for) and
solves the recording with the procedure's first method, as ``benchctl run`` would; the gauge-free errors
(``model.parameter_errors``) of all trials give each target's Monte Carlo value with its sampling error:

    J^2 = mean_t m_t,  m_t = mean of the squared errors of trial t over the target's entries,
    se(J) = std(m_t) / (2 J sqrt(n_trials))     (delta method)

A target is met within its sampling error when J <= target + 2 se(J). A trial whose solver fails is counted and
makes the verification fail (a calibration that does not come out is not a calibration that met the spec).

Trials run in parallel: on the local cores (a process pool) by default, or on a Dask cluster when a scheduler
address is given (``distributed.Client``; the extra ``dask``).
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from benchctl.errors import InputError

LEVER_ARM_TRUTH_M = 0.02  # the truth's lever arm when the model estimates one (benchmarks/accuracy.py's variant)
SAMPLING_SIGMAS = 2.0


@dataclass(frozen=True)
class TrialSetup:
    """What every trial needs (picklable: it travels to worker processes or Dask workers)."""

    procedure: object
    sigma_f: tuple
    sigma_w: tuple
    method: str
    lever_arm: bool
    earth_rate: bool


def run_trial(setup: TrialSetup, seed: int):
    """(errors per triad as model.parameter_errors, seconds) of one simulated and solved run, or (message,
    seconds) when the solver fails."""
    from benchctl.calib.model import parameter_errors
    from benchctl.simulate import simulate_procedure
    from benchctl.solve import solve_recording

    t0 = time.perf_counter()
    sf, sw = np.asarray(setup.sigma_f), np.asarray(setup.sigma_w)
    recording, truth = simulate_procedure(
        setup.procedure, seed=seed, sigma_f=float(sf[0]) if np.all(sf == sf[0]) else sf,
        sigma_w=float(sw[0]) if np.all(sw == sw[0]) else sw, earth_rate=setup.earth_rate,
        lever_arm_m=LEVER_ARM_TRUTH_M if setup.lever_arm else 0.0)
    try:
        cal = solve_recording(recording, setup.method, lever_arm=True if setup.lever_arm else "auto")
    except Exception as exc:  # noqa: BLE001 - a failed trial is counted, never hidden
        return f"seed {seed}: {type(exc).__name__}: {exc}", time.perf_counter() - t0
    return parameter_errors(cal, truth), time.perf_counter() - t0


def _run_pair(args):
    return run_trial(*args)


@dataclass
class TargetCheck:
    target: object  # spec.Target
    bound: float
    monte_carlo: float
    sampling_error: float

    @property
    def met(self) -> bool:
        return self.monte_carlo <= self.target.value + SAMPLING_SIGMAS * self.sampling_error


@dataclass
class MonteCarlo:
    trials: int
    checks: list[TargetCheck]
    failures: list[str]
    J: dict  # model.j_metrics of the solved trials
    wall_s: float
    median_trial_s: float
    where: str  # "local, N processes" or "dask SCHEDULER"
    seeds: tuple = field(default=())

    @property
    def ok(self) -> bool:
        return not self.failures and all(c.met for c in self.checks)

    def to_dict(self) -> dict:
        return {"trials": self.trials, "ok": self.ok, "failures": list(self.failures), "where": self.where,
                "wall_s": self.wall_s, "median_trial_s": self.median_trial_s,
                "seeds": [int(self.seeds[0]), int(self.seeds[-1])] if self.seeds else [],
                "targets": [{"key": c.target.key, "label": c.target.label(), "target": c.target.value,
                             "bound": c.bound, "monte_carlo": c.monte_carlo, "sampling_error": c.sampling_error,
                             "met": c.met} for c in self.checks]}


def target_statistic(errors: list[dict], target) -> tuple[float, float]:
    """(J, se(J)) of one target over the trials' errors (module docstring)."""
    per_trial = []
    for e in errors:
        values = np.asarray(e[target.triad][target.quantity], float)
        if target.entry is not None:
            values = values[target.entry:target.entry + 1]
        per_trial.append(float(np.mean(values**2)))
    m = np.asarray(per_trial)
    J = math.sqrt(float(np.mean(m)))
    se = float(np.std(m, ddof=1) / math.sqrt(len(m))) / (2 * J) if len(m) > 1 and J > 0 else math.inf
    return J, se


def _map_local(setup: TrialSetup, seeds, jobs: int):
    if jobs <= 1:
        return [run_trial(setup, s) for s in seeds]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(_run_pair, [(setup, s) for s in seeds]))


def _map_dask(setup: TrialSetup, seeds, scheduler: str, connect_timeout_s: float):
    try:
        from distributed import Client
    except ImportError:
        raise InputError("--scheduler needs the Dask client: pip install 'benchctl[dask]'") from None
    try:
        client = Client(scheduler, timeout=f"{connect_timeout_s}s")
    except (OSError, TimeoutError) as exc:
        raise InputError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc})") from None
    try:
        futures = client.map(run_trial, [setup] * len(seeds), list(seeds), pure=False)
        return client.gather(futures)
    finally:
        client.close()


def monte_carlo(procedure, targets, sigma_f, sigma_w, bound=None, trials: int = 50, seed0: int = 1,
                jobs: int | None = None, scheduler: str | None = None, lever_arm: bool = False,
                earth_rate: bool | None = None, connect_timeout_s: float = 20.0) -> MonteCarlo:
    """Simulate and solve ``trials`` runs of ``procedure`` (seeds seed0 ...) and check each target (spec.Target)
    against the Monte Carlo J within its sampling error. ``bound``: the plan's CrlbResult, reported beside it.
    sigma_f, sigma_w: white noise per sample (3 each). jobs: local processes (default: every core);
    scheduler: a Dask scheduler address instead (connect_timeout_s: how long to try reaching it)."""
    if trials < 2:
        raise InputError(f"--verify: expected at least 2 trials for a sampling error, got {trials}")
    earth = bool(procedure.site.get("earth_rate")) if earth_rate is None else earth_rate
    setup = TrialSetup(procedure=procedure, sigma_f=tuple(np.broadcast_to(sigma_f, 3).tolist()),
                       sigma_w=tuple(np.broadcast_to(sigma_w, 3).tolist()), method=procedure.methods[0],
                       lever_arm=lever_arm, earth_rate=earth)
    seeds = tuple(range(seed0, seed0 + trials))
    t0 = time.perf_counter()
    if scheduler:
        results, where = _map_dask(setup, seeds, scheduler, connect_timeout_s), f"dask {scheduler}"
    else:
        jobs = jobs or os.cpu_count() or 1
        results, where = _map_local(setup, seeds, min(jobs, trials)), f"local, {min(jobs, trials)} process(es)"
    wall = time.perf_counter() - t0
    errors = [r for r, _ in results if not isinstance(r, str)]
    failures = [r for r, _ in results if isinstance(r, str)]
    checks = []
    if len(errors) > 1:
        for tg in targets:
            J, se = target_statistic(errors, tg)
            b = tg.achieved(bound.J, bound.std) if bound is not None else math.nan
            checks.append(TargetCheck(tg, b, J, se))
    from benchctl.calib.model import j_metrics

    return MonteCarlo(trials=trials, checks=checks, failures=failures, J=j_metrics(errors) if errors else {},
                      wall_s=wall, median_trial_s=float(np.median([s for _, s in results])), where=where,
                      seeds=seeds)
