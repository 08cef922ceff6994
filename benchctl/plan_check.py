"""Can this station execute this procedure? The refusals ``benchctl check`` and ``benchctl run`` share.

A procedure file can be valid and still be a plan the bench must not or cannot run: a spin beyond the table's
``max_rate``, a ramp outside ``[min_accel, max_accel]``, a step longer than ``max_segment``, a run longer than
``max_run`` (the station's limits, :class:`drivers.base.TableLimits`), a sample rate the IMU driver cannot
stream, or a step too short for the runner to take a segment from. Each refusal names the file, the line, the
step's key and the limit::

    paper.yaml:14: mountings[1].steps[1].spin.rate: 2000 rad/s is beyond the station's max_rate 27.9 rad/s
    (station sim); expected |rate| <= 27.9 rad/s

:func:`bound_work_problems` says when the accuracy bound (the Cramer-Rao bound ``check`` prints) would take
more memory than a bench PC has, *before* it allocates anything.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from drivers.base import TableLimits

# The runner takes a segment's steadiness from the mean |gyro| over the first and last quarter of it
# (runner.unsteady_segment): at least 5 samples each.
MIN_SEGMENT_SAMPLES = 20
# The bound evaluates every sample of a spin at once: about 800 bytes each (measured, benchmarks/README_reliability.md).
BOUND_BYTES_PER_SAMPLE = 800
MAX_BOUND_BYTES = 1 << 30
MAX_BOUND_SAMPLES = 20_000_000  # samples of a whole plan (some bounds simulate it), about 1.6 GB in all


@dataclass(frozen=True)
class PlanProblem:
    """One refusal: ``where`` is ``file:line: key`` (or the procedure's name), ``message`` what is wrong and
    what was expected."""

    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


class _Locator:
    """``file:line: key`` of a procedure's values (the file is read again only to find lines)."""

    def __init__(self, procedure):
        self.doc = None
        self.name = str(procedure.path) if getattr(procedure, "path", None) else procedure.name
        path = getattr(procedure, "path", None)
        if path is not None:
            from benchctl.yamlpos import YamlDocument

            try:
                self.doc = YamlDocument.from_file(path, ValueError)
            except ValueError:
                self.doc = None

    def __call__(self, path: tuple, *fallbacks: tuple) -> str:
        from benchctl.yamlpos import format_path

        if self.doc is None:
            return f"{self.name}: {format_path(path)}" if path else self.name
        for candidate in (path, *fallbacks):  # the first key the file gives (a step's accel or defaults.accel)
            if not candidate or self.doc.node(candidate) is not self.doc.node(candidate[:-1]):
                return f"{self.name}:{self.doc.line(candidate)}: {format_path(candidate)}"
        return f"{self.name}:{self.doc.line(path)}: {format_path(path)}"  # a default: the step's line


def _g(x: float) -> str:
    return f"{x:.4g}"


def plan_problems(procedure, limits: TableLimits, *, station: str = "", imu_driver=None,
                  imu_options: dict | None = None) -> list[PlanProblem]:
    """Everything that stops ``station`` from executing ``procedure`` (empty: it can). ``imu_driver``: the
    station's IMU driver class, asked ``rate_problem(rate_hz, options)`` when it has one."""
    where = _Locator(procedure)
    problems: list[PlanProblem] = []
    of = f" (station {station})" if station else ""
    rate_hz = float(procedure.sample_rate_hz)

    rate_problem = _imu_rate_problem(rate_hz, imu_driver, imu_options or {})
    if rate_problem:
        problems.append(PlanProblem(where(("sample_rate",)), rate_problem))
    min_s = MIN_SEGMENT_SAMPLES / rate_hz if rate_hz > 0 else math.inf

    for entry in procedure.plan():
        if entry["step"] is None:  # the ramp down at a mounting's end: its acceleration is the last spin's
            continue
        m, j = entry["mounting"], entry["step"]
        step = procedure.mountings[m].steps[j]
        sp = ("mountings", m, "steps", j, step.kind)
        label = f"mounting {m + 1} step {j + 1}"
        if step.kind == "spin":
            if not abs(step.rate_rad_s) <= limits.max_rate_rad_s:
                problems.append(PlanProblem(where(sp + ("rate",)), (
                    f"{_g(step.rate_rad_s)} rad/s is beyond the station's max_rate {_g(limits.max_rate_rad_s)} "
                    f"rad/s{of}; expected |rate| <= {_g(limits.max_rate_rad_s)} rad/s")))
            a = step.accel_rad_s2
            if not limits.min_accel_rad_s2 <= a <= limits.max_accel_rad_s2:
                which = "max_accel" if a > limits.max_accel_rad_s2 else "min_accel"
                problems.append(PlanProblem(where(sp + ("accel",), ("defaults", "accel")), (
                    f"{label}: a ramp at {_g(a)} rad/s^2 is outside the station's acceleration limits{of} "
                    f"({which}); expected {_g(limits.min_accel_rad_s2)} to {_g(limits.max_accel_rad_s2)} rad/s^2")))
        if not step.duration_s >= min_s:
            problems.append(PlanProblem(where(sp + ("duration",)), (
                f"{_g(step.duration_s)} s holds fewer than {MIN_SEGMENT_SAMPLES} samples at {_g(rate_hz)} Hz, "
                f"too few for the runner to take a steady segment; expected at least {_g(min_s)} s")))
        step_s = entry["ramp_s"] + entry["settle_s"] + entry["duration_s"]
        if not step_s <= limits.max_segment_s:
            key = max(("duration", step.duration_s), ("settle", step.settle_s), key=lambda kv: kv[1])[0]
            problems.append(PlanProblem(where(sp + (key,), ("defaults", key)), (
                f"{label} takes {_g(step_s)} s (ramp {_g(entry['ramp_s'])} s, settle {_g(step.settle_s)} s, "
                f"record {_g(step.duration_s)} s), beyond the station's max_segment {_g(limits.max_segment_s)} s"
                f"{of}; expected at most {_g(limits.max_segment_s)} s per step")))
    total = procedure.bench_time_s()
    if not total <= limits.max_run_s:
        problems.append(PlanProblem(where(("mountings",)), (
            f"the plan takes {_g(total)} s of bench time, beyond the station's max_run {_g(limits.max_run_s)} s{of}; "
            f"expected at most {_g(limits.max_run_s)} s")))
    return problems


def _imu_rate_problem(rate_hz: float, driver, options: dict) -> str | None:
    """Why the IMU cannot stream at ``rate_hz``: the driver's own ``rate_problem`` when it has one, else the rule
    every driver in ``drivers/`` follows (a whole number of Hz in 1..2000)."""
    ask = getattr(driver, "rate_problem", None)
    if ask is not None:
        return ask(rate_hz, options)
    if not (math.isfinite(rate_hz) and rate_hz == round(rate_hz) and 1 <= rate_hz <= 2000):
        return (f"the IMU cannot stream at {rate_hz:g} Hz; expected a whole number of Hz from 1 to 2000 (the "
                "output rates of the IMU drivers)")
    return None


def bound_work_problems(procedure) -> list[PlanProblem]:
    """Plans whose accuracy bound would need more than MAX_BOUND_BYTES (the bound evaluates each spin's samples
    at once) or more than MAX_BOUND_SAMPLES in all. Checked from the plan's numbers alone, before anything is
    allocated."""
    where = _Locator(procedure)
    rate_hz = float(procedure.sample_rate_hz)
    problems = []
    total = procedure.bench_time_s() * rate_hz
    if not total <= MAX_BOUND_SAMPLES:  # a plan the multi-position bound simulates whole (calib/multipos_crlb.py)
        problems.append(PlanProblem(where(("mountings",)), (
            f"the accuracy bound cannot be computed for this plan: it holds {total:.3g} samples in all (at most "
            f"{MAX_BOUND_SAMPLES:.3g}); expected a shorter plan or a lower sample rate")))
    for m, mounting in enumerate(procedure.mountings):
        for j, step in enumerate(mounting.steps):
            n = step.duration_s * rate_hz
            need = n * BOUND_BYTES_PER_SAMPLE
            if step.kind == "spin" and not need <= MAX_BOUND_BYTES:
                problems.append(PlanProblem(where(("mountings", m, "steps", j, step.kind, "duration")), (
                    f"the accuracy bound cannot be computed for this plan: the spin holds {n:.3g} samples, and "
                    f"evaluating them would need {need / 2**30:.3g} GiB (at most {MAX_BOUND_BYTES / 2**30:g} GiB); "
                    "expected a shorter spin or a lower sample rate")))
    return problems


def station_plan_problems(procedure, config) -> list[PlanProblem]:
    """:func:`plan_problems` for a loaded station file (:class:`benchctl.station.StationConfig`)."""
    driver, options = None, {}
    if config.imu is not None:
        from drivers import load_imu_driver

        driver, options = load_imu_driver(config.imu.name), dict(config.imu.options)
    station = f"{config.id}" + (f", {Path(config.path).name}" if config.path else "")
    return plan_problems(procedure, config.table_limits, station=station, imu_driver=driver, imu_options=options)


def refusal(problems: list[PlanProblem]) -> str:
    """One message for a list of problems: the first in full, the count of the others."""
    first = str(problems[0])
    more = f" (and {len(problems) - 1} more problem(s): benchctl check lists them)" if len(problems) > 1 else ""
    return f"{first}{more}"
