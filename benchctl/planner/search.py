"""The search for the shortest plan: discrete choices around the convex duration program.

For given mountings, steps and rate the durations come from the convex program of
:mod:`benchctl.planner.information`; what remains discrete is searched around it:

1. the mountings: one per IMU axis (the gyro matrix needs spins about three independent axes), each axis in the
   first orientation the fixture allows (``+`` before ``-``); more mountings (the flipped orientations) are moves;
2. each mounting's steps: seeds ``spin+ spin-`` (both directions: the gyro bias from every spin sample),
   ``stop spin+ spin- stop`` and the paper's ``stop spin+ stop``, then steepest descent over the moves: drop a
   step, add a stop at either end, add a spin in either direction, add or drop a mounting;
3. the rate: the structure search runs at the bench's max_rate (the gyro information grows as rate^2, the ramps
   as rate), then a golden-section search over [max_rate / 4, max_rate] for the best structure, and one more
   descent at that rate.

The cost of a candidate is its bench time: remounting, ramps, settling and the recorded durations (each stop
placed opposite the previous one by lengthening the spin before it, :func:`information.snap_stop_angles`). The
search works with SEARCH_DRAWS start angles; the final durations are solved again with the bound's 64, written
as a procedure, read back, and checked against the exact bound of that procedure (``crlb_for_procedure``, what
``benchctl check`` prints); if the linearisation left a target short, the durations are scaled until it is met.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from benchctl.calib.crlb import START_ANGLE_DRAWS, crlb_for_procedure
from benchctl.errors import InputError
from benchctl.planner.information import (
    SPIN_NEG, SPIN_POS, STOP, DurationProgram, InformationModel, Motion, MountingShape, Shape, build_procedure,
    overhead_s, snap_stop_angles, table_angles, target_weights,
)
from benchctl.planner.spec import Bench, PlanSpec

SEARCH_DRAWS = 16
MAX_STEPS_PER_MOUNTING = 6
MAX_MOUNTINGS_PLANNED = 6
MAX_DESCENT_STEPS = 12
IMPROVEMENT_S = 0.5  # a move must save at least this much bench time to be taken
PAPER_RATE_RAD_S = 2.0  # the seed paper's spin rate (DESIGN.md section 7)
PAPER_ANGLES = 24  # angles between a paper-shaped mounting's two stops at which its information is taken
PAPER_REFERENCE_S = 100.0
PAPER_TOLERANCE = 0.005  # of T: the linearised T_min's error (the spins' rate uncertainty), checked exactly
RATE_SEARCH_LOW = 0.25  # of max_rate
GOLDEN_STEPS = 6  # the rate to within 0.618^8 of the range: the bench time is flat there to about a second
DURATION_STEP_S = 0.01  # written durations are rounded up to this


class PlanInfeasible(InputError):
    """No plan on this bench meets the spec; the message names the target and what would meet it."""


@dataclass
class Candidate:
    shape: Shape
    motion: Motion
    durations: np.ndarray | None  # s per step (snapped), None when no durations meet the targets
    bench_time_s: float  # math.inf when infeasible
    c: np.ndarray | None = None  # (bound / target)^2 per target
    observable: bool = True

    @property
    def feasible(self) -> bool:
        return self.durations is not None


@dataclass
class PaperPlan:
    """The paper's shape (three mountings, stop-spin-stop of equal T at 2 rad/s) that meets the spec."""

    T_s: float
    bench_time_s: float
    procedure: object
    bound: object


@dataclass
class PlanResult:
    spec: PlanSpec
    bench: Bench
    procedure: object  # benchctl.procedure.Procedure of the written text
    text: str
    bound: object  # CrlbResult of the procedure (exact)
    achieved: list  # per spec target: the bound's value
    shape: Shape
    motion: Motion
    bench_time_s: float
    recording_s: float
    remount_s: float
    paper: PaperPlan | None
    elapsed_s: float
    evaluated: int = 0
    notes: list = field(default_factory=list)


def effective_bench(spec: PlanSpec, limits=None) -> Bench:
    """The spec's bench within a station's table limits (drivers.base.TableLimits), when given."""
    b = spec.bench
    if limits is None:
        return b
    return Bench(max_rate_rad_s=min(b.max_rate_rad_s, limits.max_rate_rad_s),
                 max_accel_rad_s2=min(b.max_accel_rad_s2, limits.max_accel_rad_s2), remount_s=b.remount_s,
                 settle_s=b.settle_s, sample_rate_hz=b.sample_rate_hz, orientations=b.orientations,
                 max_segment_s=min(b.max_segment_s, limits.max_segment_s),
                 max_run_s=min(b.max_run_s, limits.max_run_s))


def base_axes(orientations) -> list[str]:
    """One allowed orientation per IMU axis letter (``+`` preferred), in x, y, z order."""
    out = []
    for letter in "xyz":
        allowed = [o for o in ("+" + letter, "-" + letter) if o in orientations]
        if allowed:
            out.append(allowed[0])
    return out


class Planner:
    """The search for one spec on one bench (module docstring)."""

    def __init__(self, spec: PlanSpec, bench: Bench):
        self.spec, self.bench = spec, bench
        self.sigma = np.concatenate(spec.noise.per_sample(bench.sample_rate_hz))
        self.weights = target_weights(spec.targets)
        self._models: dict = {}
        self._seen: dict = {}
        self.evaluated = 0

    # -- evaluation ------------------------------------------------------------------------------------
    def motion(self, rate: float) -> Motion:
        b = self.bench
        return Motion(rate_rad_s=float(rate), accel_rad_s2=b.max_accel_rad_s2, settle_s=b.settle_s,
                      sample_rate_hz=b.sample_rate_hz)

    def information_model(self, motion: Motion, draws: int) -> InformationModel:
        key = (motion, draws)
        if key not in self._models:
            m = self.spec.model
            self._models[key] = InformationModel(motion, self.spec.site, self.sigma, lever_arm=m.lever_arm,
                                                 g_sensitivity=m.g_sensitivity, gauge=self.spec.gauge, draws=draws)
        return self._models[key]

    def program(self, shape: Shape, motion: Motion, draws: int) -> DurationProgram:
        info = self.information_model(motion, draws).assemble(shape)
        lower = np.array([motion.min_duration(s) for m in shape for s in m.steps])
        # a step's ramp and settling count against max_segment (as the station's plan check counts them)
        entries = [e for e in build_procedure(shape, lower, motion, {}).plan() if e["step"] is not None]
        upper = np.array([self.bench.max_segment_s - e["ramp_s"] - e["settle_s"] for e in entries])
        budget = self.bench.max_run_s - overhead_s(shape, motion)
        return DurationProgram(info, self.weights, lower, upper, budget)

    def evaluate(self, shape: Shape, motion: Motion, draws: int = SEARCH_DRAWS) -> Candidate:
        key = (shape, motion, draws)
        if key in self._seen:
            return self._seen[key]
        self.evaluated += 1
        prog = self.program(shape, motion, draws)
        if np.any(prog.upper < prog.lower) or prog.budget <= prog.lower.sum():
            cand = Candidate(shape, motion, None, math.inf)
        elif not prog.observable():
            cand = Candidate(shape, motion, None, math.inf, observable=False)
        else:
            sol = prog.solve()
            if not sol.success:
                cand = Candidate(shape, motion, None, math.inf, c=sol.c)
            else:
                t = snap_stop_angles(shape, sol.t, motion)
                cost = self.bench_time(shape, t, motion)
                cand = Candidate(shape, motion, t, cost, c=sol.c)
        self._seen[key] = cand
        return cand

    def bench_time(self, shape: Shape, durations, motion: Motion) -> float:
        return (build_procedure(shape, durations, motion, self.spec.site).bench_time_s()
                + self.bench.remount_s * len(shape))

    # -- moves -----------------------------------------------------------------------------------------
    def neighbours(self, shape: Shape):
        for p, m in enumerate(shape):
            def with_steps(steps, p=p, m=m):
                return shape[:p] + (MountingShape(m.axis, tuple(steps)),) + shape[p + 1:]

            for i in range(len(m.steps)):
                steps = m.steps[:i] + m.steps[i + 1:]
                if any(s.kind == "spin" for s in steps):
                    yield with_steps(steps)
            if len(m.steps) < MAX_STEPS_PER_MOUNTING:
                if m.steps[0].kind != "stop":
                    yield with_steps((STOP,) + m.steps)
                if m.steps[-1].kind != "stop":
                    yield with_steps(m.steps + (STOP,))
                yield with_steps(m.steps + (SPIN_POS,))
                yield with_steps(m.steps + (SPIN_NEG,))
            if len(shape) > 3:
                yield shape[:p] + shape[p + 1:]
        # another mounting: the flipped orientation of an axis already used (flipped mountings separate the
        # lever arm and the shaft tilt from the accelerometer bias)
        used = {m.axis for m in shape}
        for axis in dict.fromkeys(("-" if a[0] == "+" else "+") + a[1] for a in used):
            if axis in self.bench.orientations and len(shape) < MAX_MOUNTINGS_PLANNED:
                for steps in ((SPIN_POS, SPIN_NEG), (STOP, SPIN_POS)):
                    yield shape + (MountingShape(axis, steps),)

    def descend(self, start: Candidate) -> Candidate:
        best = start
        for _ in range(MAX_DESCENT_STEPS):
            trial = min((self.evaluate(s, best.motion) for s in self.neighbours(best.shape)),
                        key=lambda c: c.bench_time_s, default=best)
            if not trial.bench_time_s < best.bench_time_s - IMPROVEMENT_S:
                break
            best = trial
        return best

    def seeds(self, rate: float) -> list[Candidate]:
        motion = self.motion(rate)
        axes = base_axes(self.bench.orientations)
        out = []
        for steps in ((SPIN_POS, SPIN_NEG), (STOP, SPIN_POS, SPIN_NEG, STOP), (STOP, SPIN_POS, STOP)):
            out.append(self.evaluate(tuple(MountingShape(a, steps) for a in axes), motion))
        return out

    def best_rate(self, cand: Candidate) -> Candidate:
        """Golden-section search of the rate for the candidate's structure."""
        hi = self.bench.max_rate_rad_s
        lo = RATE_SEARCH_LOW * hi
        g = (math.sqrt(5) - 1) / 2

        def at(rate):  # rates to 0.01 rad/s, as a technician writes them
            return self.evaluate(cand.shape, self.motion(max(round(rate, 2), 0.01)))

        a, b = lo, hi
        x1, x2 = b - g * (b - a), a + g * (b - a)
        f1, f2 = at(x1), at(x2)
        for _ in range(GOLDEN_STEPS):
            if f1.bench_time_s <= f2.bench_time_s:
                b, x2, f2 = x2, x1, f1
                x1 = b - g * (b - a)
                f1 = at(x1)
            else:
                a, x1, f1 = x1, x2, f2
                x2 = a + g * (b - a)
                f2 = at(x2)
        return min([cand, f1, f2], key=lambda c: c.bench_time_s)

    def search(self) -> Candidate:
        """Seeds at max_rate, each with its best rate; then descent and rate search in turn from the best."""
        seeds = [c for c in self.seeds(self.bench.max_rate_rad_s)]
        feasible = [self.best_rate(c) for c in seeds if c.feasible]
        if not feasible:
            return min(seeds, key=lambda c: c.bench_time_s)
        best = min(feasible, key=lambda c: c.bench_time_s)
        for _ in range(4):
            trial = self.best_rate(self.descend(best))
            if not trial.bench_time_s < best.bench_time_s - IMPROVEMENT_S:
                break
            best = trial
        return best


# ----------------------------------------------------------------------------------------------- the result
def _rounded(t) -> np.ndarray:
    return np.ceil(np.asarray(t, float) / DURATION_STEP_S - 1e-9) * DURATION_STEP_S


def _bound(spec: PlanSpec, procedure, sigma) -> object:
    kwargs = {"g_sensitivity": True} if spec.model.g_sensitivity else {}
    return crlb_for_procedure(procedure, sigma_f=sigma[:3], sigma_w=sigma[3:], lever_arm=spec.model.lever_arm,
                              gauge=spec.gauge, **kwargs)


def _ratios(spec: PlanSpec, bound) -> np.ndarray:
    """(bound / target) per spec target."""
    return np.array([tg.achieved(bound.J, bound.std) / tg.value for tg in spec.targets])


def final_plan(planner: Planner, cand: Candidate, write) -> tuple:
    """Durations solved with the bound's draws, written by ``write(shape, durations, motion)`` (-> (procedure,
    text)), and lengthened until the exact bound of the written procedure meets every target."""
    spec = planner.spec
    fine = planner.evaluate(cand.shape, cand.motion, draws=START_ANGLE_DRAWS)
    t = fine.durations if fine.feasible else cand.durations
    for _ in range(6):
        t = _rounded(snap_stop_angles(cand.shape, t, cand.motion))
        procedure, text = write(cand.shape, t, cand.motion)
        bound = _bound(spec, procedure, planner.sigma)
        r = _ratios(spec, bound)
        if np.all(r <= 1.0):
            return procedure, text, bound, t
        # c is homogeneous of degree -1 in the durations: scale them all by the worst (bound / target)^2
        t = t * float(np.max(r)) ** 2 * 1.0005
    raise RuntimeError(f"the planned durations did not meet the targets after rescaling ({r.tolist()})")


def paper_shaped(spec: PlanSpec, bench: Bench, sigma) -> PaperPlan | None:
    """The shortest paper-shaped plan that meets the spec: three mountings (one per axis), stop, spin at 2 rad/s
    (the bench's max_rate if lower) and stop, all of the same T, on the spec's bench. None when the bench cannot
    spin about three axes.

    The bound of this shape is not monotonic in T: the angle between a mounting's two stops turns with T. At a
    fixed angle alpha the information scales with T, so T_min(alpha) comes from one evaluation of the duration
    program per alpha (PAPER_ANGLES of them); the shortest integer T with T >= T_min(alpha(T)) is then checked
    against the exact bound (and lengthened a second at a time if the linearisation left it short)."""
    axes = base_axes(bench.orientations)
    if len(axes) < 3:
        return None
    motion = Motion(min(PAPER_RATE_RAD_S, bench.max_rate_rad_s), bench.max_accel_rad_s2, bench.settle_s,
                    bench.sample_rate_hz)
    shape = tuple(MountingShape(a, (STOP, SPIN_POS, STOP)) for a in axes)
    weights = target_weights(spec.targets)
    alphas = 2 * math.pi * np.arange(PAPER_ANGLES) / PAPER_ANGLES
    need = []
    for alpha in alphas:
        im = InformationModel(motion, spec.site, sigma, lever_arm=spec.model.lever_arm,
                              g_sensitivity=spec.model.g_sensitivity, gauge=spec.gauge, stop_angle_rad=alpha)
        prog = DurationProgram(im.assemble(shape), weights, np.zeros(9), np.full(9, np.inf))
        t_ref = np.full(9, PAPER_REFERENCE_S)
        if not prog.observable(t_ref):
            return None
        need.append(PAPER_REFERENCE_S * float(np.max(prog.evaluate(t_ref)[0])))
    need = np.array(need)

    def alpha_of(T):
        angles = table_angles(shape[0], [T] * 3, motion)
        return (angles[2] - angles[0]) % (2 * math.pi)

    def at(T):
        proc = build_procedure(shape, [float(T)] * 9, motion, spec.site, name="paper-shaped")
        return proc, _bound(spec, proc, sigma)

    # the first T whose linearised T_min it reaches to within PAPER_TOLERANCE is tried against the exact bound;
    # failing that the next such T, and so on (a second at a time once past the largest T_min)
    T = max(math.floor(float(need.min())), 1)
    while True:
        t_min = float(np.interp(alpha_of(T), alphas, need, period=2 * math.pi))
        if T >= t_min * (1 - PAPER_TOLERANCE) or T > need.max():
            proc, bound = at(T)
            if float(np.max(_ratios(spec, bound))) <= 1.0:
                break
        T += 1
    return PaperPlan(T_s=float(T), bench_time_s=proc.bench_time_s() + bench.remount_s * len(shape), procedure=proc,
                     bound=bound)


def infeasibility(planner: Planner, best: Candidate) -> str:
    """Why no plan meets the spec, naming the target and what would meet it."""
    spec, bench = planner.spec, planner.bench
    motion = planner.motion(bench.max_rate_rad_s)
    axes = [a for a in bench.orientations]
    richest = tuple(MountingShape(a, (STOP, SPIN_POS, SPIN_NEG, STOP)) for a in axes)
    proc = build_procedure(richest, [60.0] * (4 * len(axes)), motion, spec.site)
    bound = _bound(spec, proc, planner.sigma)
    unreachable = [tg for tg in spec.targets if not math.isfinite(tg.achieved(bound.J, bound.std))]
    if unreachable:
        missing = [letter for letter in "xyz" if not any(o[1] == letter for o in bench.orientations)]
        what = (f"allow an orientation with the {' and '.join(missing)} axis along the shaft "
                f"(bench.orientations: {' or '.join('+' + m + ', -' + m for m in missing)})" if missing else
                "change the model (" + "; ".join(bound.problems[1:2] or bound.problems[:1]) + ")")
        names = ", ".join(tg.label() for tg in unreachable)
        return (f"{spec.where(unreachable[0].key)}: {names} cannot be determined on this bench with any durations "
                f"({bound.problems[0] if bound.problems else 'not observable'}); to meet it, {what}")
    # observable, so only the time limits stand in the way
    prog = planner.program(best.shape, best.motion, START_ANGLE_DRAWS)
    free = prog.relaxed().solve()
    budget = min(prog.budget, float(np.sum(np.minimum(prog.upper, 1e9))))
    closest = prog.least_violation(budget)
    worst = int(np.argmax(closest.c))
    tg = spec.targets[worst]
    reach = tg.value * math.sqrt(closest.c[worst])
    needed_run = free.t.sum() + overhead_s(best.shape, best.motion)
    limit = ("max_run" if needed_run > bench.max_run_s else "max_segment")
    limit_value = bench.max_run_s if limit == "max_run" else bench.max_segment_s
    fix = (f"max_run of at least {math.ceil(needed_run)} s" if limit == "max_run" else
           f"max_segment of at least {math.ceil(float(np.max(free.t)) + 20)} s")
    u = f" {tg.unit()}" if tg.unit() else ""
    return (f"{spec.where(tg.key)}: {tg.label()} {tg.value:.3g}{u} cannot be met within the bench's {limit} "
            f"{limit_value:g} s (bench.{limit} or the station's table limits): the closest plan reaches "
            f"{reach:.3g}{u}; a target of {reach:.3g}{u}, or a {fix}, would meet it")


def plan(spec: PlanSpec, limits=None, write=None, compare: bool = True) -> PlanResult:
    """The shortest procedure that meets ``spec`` on its bench (within a station's ``limits``). ``write``:
    (shape, durations, motion) -> (procedure, text), default :func:`benchctl.planner.output.procedure_text`."""
    from benchctl.planner.output import writer

    t0 = time.perf_counter()
    bench = effective_bench(spec, limits)
    planner = Planner(spec, bench)
    write = write or writer(spec, bench)
    best = planner.search()
    if not best.feasible:
        raise PlanInfeasible(infeasibility(planner, best))
    procedure, text, bound, t = final_plan(planner, best, write)
    paper = paper_shaped(spec, bench, planner.sigma) if compare else None
    bench_time = procedure.bench_time_s() + bench.remount_s * len(best.shape)
    return PlanResult(spec=spec, bench=bench, procedure=procedure, text=text, bound=bound,
                      achieved=[tg.achieved(bound.J, bound.std) for tg in spec.targets], shape=best.shape,
                      motion=best.motion, bench_time_s=bench_time, recording_s=float(np.sum(t)),
                      remount_s=bench.remount_s * len(best.shape), paper=paper,
                      elapsed_s=time.perf_counter() - t0, evaluated=planner.evaluated)
