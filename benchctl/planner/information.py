"""The Fisher information of a plan as a sum over its steps, and the shortest durations that meet the targets.

The information of a turntable run is a sum over its segments (``crlb.py``: F = sum_k J_k^T Sigma^-1 J_k). A
stop's model is constant, so its information is exactly its duration times a per-second information; a spin's is
too, up to its own phase and rate, which only that spin sees: marginalising them (the Schur complement over the
spin's own columns) at a reference duration leaves a per-second information over the shared parameters that
scales with the duration to within the small share the rate's uncertainty takes (a check against the exact bound
of the written procedure closes the gap, :mod:`benchctl.planner.search`). So for given mountings, rates and
directions,

    F_d(t) = sum_k t_k Phi_k,d        (d: a start angle of every mounting, as the bound averages over them)

is linear in the durations t, and each target is a linear functional of the mean gauge-free covariance,

    c_j(t) = w_j . mean_d diag(P F_d(t)^-1 P^T) <= 1,

P the map from the parameters to (S_f, b_f, S_w, b_w) with the Procrustes gauge removed (``crlb.py``) and w_j the
target's weights (1/(n tau^2) over a J's n entries, 1/tau^2 on one entry). Each c_j is a sum of matrix-fractional
functions of an affine F: convex in t; so "least total duration subject to every target" is a convex program,
solved here by SLSQP with the analytic gradient dc_j/dt_k = -w_j . mean_d diag(P F_d^-1 Phi_k,d F_d^-1 P^T).

A mounting's steps touch only the global parameters, the mounting's own frame and their own columns, so the
information is computed (and cached) mounting by mounting and assembled for any set of mountings.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from benchctl.calib.batch_model import BatchModel
from benchctl.calib.crlb import START_ANGLE_DRAWS, _start_angles, plan_geometry, procrustes_projection, stop_jacobians
from benchctl.calib.experiment import experiment_from_procedure, site_of
from benchctl.procedure import Limits, Mounting, Procedure, SpinStep, StopStep

REFERENCE_SPIN_S = 20.0  # duration at which a spin's per-second information is taken (many revolutions)
REFERENCE_STOP_S = 10.0
MIN_STOP_S = 1.0  # shortest stop planned: a mean over 100 samples at 100 Hz, well above the runner's 20 samples
MIN_SPIN_REVOLUTIONS = 2.5  # the spectral solver needs 2 (fft.MIN_REVOLUTIONS); a margin for ramps and timing
MAX_MOUNTINGS = 12
NULL_RTOL = 1e-10  # as crlb.NULL_RTOL: eigenvalues of the scaled information below this are a null direction
_OFF = ~np.eye(3, dtype=bool)
_GROUP_ROWS = {  # rows of (vec_row S_f, b_f, vec_row S_w, b_w) per triad and quantity, in ENTRIES order
    ("accelerometer", "scale"): [0, 4, 8], ("accelerometer", "misalignment"): list(np.flatnonzero(_OFF.ravel())),
    ("accelerometer", "bias"): [9, 10, 11],
    ("gyroscope", "scale"): [12, 16, 20], ("gyroscope", "misalignment"): list(12 + np.flatnonzero(_OFF.ravel())),
    ("gyroscope", "bias"): [21, 22, 23]}


# ----------------------------------------------------------------------------------------------- shapes
@dataclass(frozen=True)
class Step:
    """One planned step: ``stop``, or ``spin`` in ``direction`` +1 / -1 at the plan's rate."""

    kind: str
    direction: int = 0

    def __str__(self) -> str:
        return "stop" if self.kind == "stop" else ("spin+" if self.direction > 0 else "spin-")


STOP, SPIN_POS, SPIN_NEG = Step("stop"), Step("spin", +1), Step("spin", -1)


@dataclass(frozen=True)
class MountingShape:
    """A mounting's IMU axis along the shaft (+x ... -z) and its steps in order."""

    axis: str
    steps: tuple[Step, ...]

    def __str__(self) -> str:
        return f"{self.axis}: " + ", ".join(map(str, self.steps))

    @property
    def has_spin(self) -> bool:
        return any(s.kind == "spin" for s in self.steps)


Shape = tuple[MountingShape, ...]


@dataclass(frozen=True)
class Motion:
    """How the table moves: the spin rate (rad/s), the ramp acceleration (rad/s^2), the settling time before
    every recorded step (s) and the sample rate (Hz)."""

    rate_rad_s: float
    accel_rad_s2: float
    settle_s: float
    sample_rate_hz: float

    def min_duration(self, step: Step) -> float:
        if step.kind == "stop":
            return MIN_STOP_S
        return MIN_SPIN_REVOLUTIONS * 2 * math.pi / self.rate_rad_s


_PROMPT_SIDE = {"+": "pointing away from the motor", "-": "pointing to the motor"}


def build_procedure(shape: Shape, durations, motion: Motion, site: dict, name: str = "plan",
                    description: str = "", methods=("auto",), gauge: str = "symmetric",
                    limits: Limits | None = None, planned=None) -> Procedure:
    """The procedure of a shape with per-step durations (s, in the shape's step order)."""
    durations = iter(np.asarray(durations, float).tolist())
    mountings, used = [], {}
    for m in shape:
        steps = []
        for step in m.steps:
            d = next(durations)
            steps.append(StopStep(d, motion.settle_s) if step.kind == "stop" else
                         SpinStep(step.direction * motion.rate_rad_s, d, motion.accel_rad_s2, motion.settle_s))
        used[m.axis] = used.get(m.axis, 0) + 1
        label = m.axis if used[m.axis] == 1 else f"{m.axis} ({used[m.axis]})"
        prompt = f"Fix the IMU with its {m.axis[1]} axis along the shaft, {_PROMPT_SIDE[m.axis[0]]}, then confirm."
        mountings.append(Mounting(name=label, axis=m.axis, prompt=prompt, steps=tuple(steps)))
    extra = {"planned": planned} if planned is not None else {}
    return Procedure(name=name, description=description, sample_rate_hz=motion.sample_rate_hz, site=dict(site),
                     mountings=tuple(mountings), methods=tuple(methods), gauge=gauge, limits=limits or Limits(),
                     sha256="", path=None, **extra)


def overhead_s(shape: Shape, motion: Motion) -> float:
    """Bench time of a shape besides its recorded durations: ramps and settling (remounting not included)."""
    return build_procedure(shape, np.zeros(sum(len(m.steps) for m in shape)), motion, {}).bench_time_s()


def snap_stop_angles(shape: Shape, durations, motion: Motion, relative_rad: float = math.pi) -> np.ndarray:
    """Durations lengthened (each spin by less than one revolution) so that every stop with a spin between it
    and the stop before it in the same mounting is at ``relative_rad`` (default: opposite) from that stop's
    table angle. The information the planner assumes for a stop depends on its angle; this makes it the same
    for any durations."""
    t = np.array(durations, float)
    offset = 0
    for m_index, m in enumerate(shape):
        idx = list(range(offset, offset + len(m.steps)))
        for j, step in enumerate(m.steps):
            if step.kind != "stop":
                continue
            prev = [i for i in range(j) if m.steps[i].kind == "stop"]
            spins = [i for i in range(prev[-1] + 1 if prev else 0, j) if m.steps[i].kind == "spin"]
            if not prev or not spins:
                continue
            angles = table_angles(m, t[idx], motion)
            delta = (angles[prev[-1]] + relative_rad - angles[j]) % (2 * math.pi)
            last = m.steps[spins[-1]]
            if last.direction < 0:
                delta = (-delta) % (2 * math.pi)
            t[idx[spins[-1]]] += delta / motion.rate_rad_s
        offset += len(m.steps)
    return t


def table_angles(m: MountingShape, durations, motion: Motion) -> list[float]:
    """Planned table angle (rad) at the first recorded sample of each step, from the mounting's start."""
    exp = experiment_from_procedure(build_procedure((m,), durations, motion, {}))
    return [s.table_angle for s in exp.segments]


# ----------------------------------------------------------------------------------------------- information
@functools.lru_cache(maxsize=4)
def start_angles(draws: int) -> np.ndarray:
    """The bound's start angles (crlb._start_angles: the same Halton points) for up to MAX_MOUNTINGS mountings:
    (draws, MAX_MOUNTINGS); read-only (cached)."""
    out = _start_angles(MAX_MOUNTINGS, draws)
    out.flags.writeable = False
    return out


@dataclass
class _MountingInfo:
    """Per-second information of each step of one mounting over (globals, frame) in the mounting's local layout:
    (steps, draws, n_local, n_local); has_frame: the mounting has a spin (2 frame columns after the globals)."""

    per_second: list[np.ndarray]
    has_frame: bool


@dataclass
class AssembledInformation:
    """The information of a shape: per_second (steps, draws, n, n) over the shared parameters and P (24, n)."""

    per_second: np.ndarray
    P: np.ndarray


class InformationModel:
    """Per-second information of the steps of any shape, for one bench, site, noise and model (cached per
    mounting). sigma: white noise per sample (accelerometer 3 m/s^2, gyroscope 3 rad/s); lever_arm,
    g_sensitivity: the bound of the model that also estimates them; stop_angle_rad: the table angle of a stop
    after a spin from the stop before it (:func:`snap_stop_angles`)."""

    def __init__(self, motion: Motion, site: dict, sigma, lever_arm: bool = False, g_sensitivity: bool = False,
                 gauge: str = "symmetric", draws: int = START_ANGLE_DRAWS, stop_angle_rad: float = math.pi):
        self.motion, self.site, self.gauge = motion, dict(site), gauge
        self.stop_angle_rad = float(stop_angle_rad)
        self.sigma = np.asarray(sigma, float)
        self.options = {"lever_arm": lever_arm}
        if g_sensitivity:
            self.options["g_sensitivity"] = True  # a BatchModel without G refuses it by name (TypeError)
        self.angles = start_angles(draws)
        self.draws = draws
        self._cache: dict = {}
        self._n_global = None
        self._P = None

    def _model(self, procedure):
        segments, st = plan_geometry(procedure)
        try:
            model = BatchModel(segments, site_of(procedure), self.gauge, **self.options)
        except TypeError as exc:  # this build's batch model does not know an option
            raise ValueError(f"the batch model of this build cannot estimate {sorted(self.options)}: {exc}") \
                from None
        return model, st

    def mounting(self, position: int, m: MountingShape) -> _MountingInfo:
        key = (position, m, self.motion)
        if key in self._cache:
            return self._cache[key]
        ref = [REFERENCE_STOP_S if s.kind == "stop" else REFERENCE_SPIN_S for s in m.steps]
        ref = snap_stop_angles((m,), ref, self.motion, self.stop_angle_rad)
        proc = build_procedure((m,), ref, self.motion, self.site)
        model, st = self._model(proc)
        if self._n_global is None:
            self._n_global = model.n_global
            S_f, b_f, S_w, b_w, _, G = model.calibration_of(st)
            L = procrustes_projection(S_f, b_f, S_w, b_w, G.shape[0])
            self._P = (L @ G)[:24, :model.n_global]
        wt = 1.0 / self.sigma
        fs = self.motion.sample_rate_hz
        n_local = model.n_global + (2 if m.has_spin else 0)
        out = []
        for k, seg in enumerate(model.segments):
            m_own = len(model.seg_cols[k])
            if seg.kind == "spin":
                J = model.jacobian(k, st) * wt[None, :, None]
                A = np.einsum("nri,nrj->ij", J, J)[None] * (fs / seg.n)
            else:
                J = stop_jacobians(model, st, k, st.theta[k] + self.angles[:, position]) * wt[None, :, None]
                A = np.einsum("dri,drj->dij", J, J) * fs
            A_ss, A_so, A_oo = A[:, :-m_own, :-m_own], A[:, :-m_own, -m_own:], A[:, -m_own:, -m_own:]
            reduced = A_ss - A_so @ np.linalg.solve(A_oo, np.swapaxes(A_so, 1, 2))
            local = np.zeros((A.shape[0], n_local, n_local))
            local[:, :reduced.shape[1], :reduced.shape[2]] = reduced  # stop-only mounting: globals only
            out.append(np.broadcast_to(local, (self.draws, n_local, n_local)))
        info = _MountingInfo(out, m.has_spin)
        self._cache[key] = info
        return info

    def assemble(self, shape: Shape) -> AssembledInformation:
        infos = [self.mounting(p, m) for p, m in enumerate(shape)]
        ng = self._n_global
        n = ng + 2 * sum(i.has_frame for i in infos)
        steps = sum(len(i.per_second) for i in infos)
        F = np.zeros((steps, self.draws, n, n))
        k, frame = 0, ng
        for info in infos:
            idx = np.arange(ng) if not info.has_frame else np.concatenate([np.arange(ng), [frame, frame + 1]])
            for A in info.per_second:
                F[k][np.ix_(np.arange(self.draws), idx, idx)] = A
                k += 1
            frame += 2 if info.has_frame else 0
        P = np.zeros((24, n))
        P[:, :ng] = self._P
        return AssembledInformation(F, P)


# ----------------------------------------------------------------------------------------------- the program
def target_weights(targets) -> np.ndarray:
    """(n_targets, 24) weights w_j: c_j = w_j . variances <= 1 (module docstring)."""
    W = np.zeros((len(targets), 24))
    for j, tg in enumerate(targets):
        rows = _GROUP_ROWS[(tg.triad, tg.quantity)]
        if tg.entry is None:
            W[j, rows] = 1.0 / (len(rows) * tg.value**2)
        else:
            W[j, rows[tg.entry]] = 1.0 / tg.value**2
    return W


@dataclass
class Durations:
    """The solution of the duration program: t (s per step), c (each target's (bound / target)^2)."""

    t: np.ndarray
    c: np.ndarray
    success: bool
    message: str = ""


class DurationProgram:
    """min sum t  s.t.  c_j(t) <= 1, lower <= t <= upper, sum t <= budget (module docstring)."""

    def __init__(self, info: AssembledInformation, weights: np.ndarray, lower, upper, budget: float = math.inf):
        Phi = info.per_second
        # spins' information does not depend on the start angle: kept once, not per draw
        self.fixed = np.array([np.all(A == A[0]) for A in Phi], bool)
        self.Phi_fixed, self.Phi_drawn = Phi[self.fixed][:, 0], Phi[~self.fixed]
        self._flat_fixed = self.Phi_fixed.reshape(len(self.Phi_fixed), Phi[0, 0].size)
        self._flat_drawn = self.Phi_drawn.reshape(len(self.Phi_drawn), Phi[0].size)
        self._shape = Phi.shape[1:]
        self.P, self.W = info.P, weights
        self.n_draws = Phi.shape[1]
        self.lower, self.upper = np.asarray(lower, float), np.asarray(upper, float)
        self.budget = budget
        self._memo = (None, None)

    def information(self, t) -> np.ndarray:
        """F_d(t) for every draw d: (draws, n, n)."""
        t = np.asarray(t, float)
        D, n, _ = self._shape
        return ((t[self.fixed] @ self._flat_fixed).reshape(1, n, n)
                + (t[~self.fixed] @ self._flat_drawn).reshape(D, n, n))

    def observable(self, t=None) -> bool:
        """Whether F(t) (default: every step at its lower bound plus 10 s) has no null direction in any draw."""
        F = self.information(self.lower + 10.0 if t is None else t)
        D = np.sqrt(np.einsum("dii->di", F))
        if np.any(D <= 0):
            return False
        ev = np.linalg.eigvalsh(F / (D[:, :, None] * D[:, None, :]))
        return bool(np.all(ev[:, 0] > NULL_RTOL * ev[:, -1]))

    def evaluate(self, t):
        """(c (targets), dc/dt (targets, steps)) at durations t."""
        t = np.asarray(t, float)
        if self._memo[0] is not None and np.array_equal(self._memo[0], t):
            return self._memo[1]
        F = self.information(t)
        D = self.n_draws
        Y = np.linalg.solve(F, np.broadcast_to(self.P.T, (D,) + self.P.T.shape))  # (d, n, 24)
        var = np.einsum("an,dna->a", self.P, Y) / D
        c = self.W @ var
        # dc_j/dt_k = -w_j . q_k,  q_k,a = mean_d Y_d[:, a]^T Phi_k,d Y_d[:, a]
        q = np.empty((t.size, Y.shape[2]))
        Ya = Y.transpose(2, 1, 0)  # (24, n, d)
        R = np.matmul(Ya, Ya.transpose(0, 2, 1)) / D  # mean_d Y_d[:, a] Y_d[:, a]^T: (24, n, n)
        q[self.fixed] = self._flat_fixed @ R.reshape(len(R), -1).T
        q[~self.fixed] = (Y[None] * np.matmul(self.Phi_drawn, Y[None])).sum(axis=2).mean(axis=1)
        grad = -self.W @ q.T
        self._memo = (t.copy(), (c, grad))
        return c, grad

    def relaxed(self) -> "DurationProgram":
        """The same program without upper bounds and total budget (what the targets alone need)."""
        out = copy.copy(self)
        out.upper = np.full_like(self.upper, np.inf)
        out.budget = math.inf
        out._memo = (None, None)
        return out

    def feasible_start(self) -> np.ndarray:
        """The lower bounds plus a common duration, scaled until every target is met (c is homogeneous of
        degree -1 in t), clipped to the upper bounds."""
        base = self.lower + 10.0
        c, _ = self.evaluate(base)
        scale = max(1.0, float(np.max(c)))
        return np.minimum(np.maximum(base * scale, self.lower), self.upper)

    def solve(self) -> Durations:
        x0 = self.feasible_start() / 100.0  # the optimiser works in units of 100 s

        def cons(x):
            c, _ = self.evaluate(x * 100.0)
            return -np.log(c)

        def cons_jac(x):
            c, g = self.evaluate(x * 100.0)
            return -(g * 100.0) / c[:, None]

        constraints = [{"type": "ineq", "fun": cons, "jac": cons_jac}]
        if math.isfinite(self.budget):
            constraints.append({"type": "ineq", "fun": lambda x: np.array([self.budget / 100.0 - x.sum()]),
                                "jac": lambda x: -np.ones((1, x.size))})
        res = minimize(lambda x: (float(x.sum()), np.ones_like(x)), x0, jac=True, method="SLSQP",
                       constraints=constraints, bounds=list(zip(self.lower / 100.0, self.upper / 100.0)),
                       options={"maxiter": 300, "ftol": 1e-10})
        t = np.clip(res.x * 100.0, self.lower, self.upper)
        c, _ = self.evaluate(t)
        ok = bool(np.all(c <= 1.0 + 1e-6) and t.sum() <= self.budget * (1 + 1e-9))
        return Durations(t=t, c=c, success=ok, message=str(res.message))

    def least_violation(self, budget: float) -> Durations:
        """Durations within ``budget`` (s, total) and the bounds that minimise the worst c_j: how close the
        targets can be come when they cannot all be met."""
        x0 = np.minimum(self.lower + max(budget - self.lower.sum(), 0.0) / len(self.lower), self.upper) / 100.0

        def objective(z):  # z = (x, s): minimise s subject to log c_j <= s
            return z[-1], np.concatenate([np.zeros(z.size - 1), [1.0]])

        def cons(z):
            c, _ = self.evaluate(z[:-1] * 100.0)
            return z[-1] - np.log(c)

        def cons_jac(z):
            c, g = self.evaluate(z[:-1] * 100.0)
            return np.hstack([-(g * 100.0) / c[:, None], np.ones((len(c), 1))])

        c0, _ = self.evaluate(x0 * 100.0)
        z0 = np.concatenate([x0, [float(np.max(np.log(c0)))]])
        constraints = [{"type": "ineq", "fun": cons, "jac": cons_jac},
                       {"type": "ineq", "fun": lambda z: np.array([budget / 100.0 - z[:-1].sum()]),
                        "jac": lambda z: -np.concatenate([np.ones(z.size - 1), [0.0]])[None]}]
        bounds = list(zip(self.lower / 100.0, self.upper / 100.0)) + [(None, None)]
        res = minimize(objective, z0, jac=True, method="SLSQP", constraints=constraints, bounds=bounds,
                       options={"maxiter": 300, "ftol": 1e-10})
        t = np.clip(res.x[:-1] * 100.0, self.lower, self.upper)
        c, _ = self.evaluate(t)
        return Durations(t=t, c=c, success=bool(np.all(c <= 1.0 + 1e-6)), message=str(res.message))
