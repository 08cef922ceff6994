"""Calibration from any plan of static poses and motions: the multi-position maximum-likelihood solver.

The accelerometer from the poses (|f| = g, each pose's gravity direction unknown), the gyro by integrating the
calibrated rate through each motion and matching the next pose's gravity direction (Tedaldi, Pretto &
Menegatti, ICRA 2014), the known angle of a rotation when the recording gives it (imucal's Ferraris rotations:
360 deg about the vertical; a vertical table's feedback), the gyro g-sensitivity G when the plan observes it,
and the vertical Earth rate when the site models it. The model and its Jacobian are in ``multipos_model.py``;
the recording's poses and motions come from ``experiment.poses_and_motions``.

Steps:
1. noise per channel from the scatter inside the poses;
2. start from the data, never from S = I: a sphere fit of the poses' raw accelerometer means (scale and bias,
   so raw counts work), the gyro bias from the poses' mean raw rate, the gyro scale by a 1-D search over the
   rotations (each motion's angle error against its known angle or its next pose);
3. Levenberg-Marquardt on every parameter (analytic Jacobian), the gauge fixed by S_f's subspace;
4. variance components: a residual group (pose accelerometers, pose gyros, motions) whose chi-square exceeds
   its 99 % point gets its noise scaled to its own residuals and the fit repeated, so that the reported sigma
   never claims more than the data support;
5. covariance from the inverse Fisher information; the bound of the same model (:func:`bound`);
6. a result that never lies (:func:`check_result`, the residual test of ``sanity`` in this model's terms): per
   channel the residual RMS per pose sample (its scatter about the pose mean plus the fitted mean's misfit)
   over the white noise the poses show (first differences) must not exceed ``sanity.RESIDUAL_RATIO_MAX``
   (1.5); per motion group (rotations, transports) the whitened residual RMS per degree of freedom (angle
   errors over the gyro white noise integrated through each motion) must not exceed MOTION_RATIO_MAX (5).
   A result that fails is refused (``sanity.ResultRejected``), never returned.

The gauge: with poses only the common rotation of the frame is free, as on the turntable; the result is given in
the symmetric or upper-triangular gauge of DESIGN.md 3. A Ferraris plan (six poses, +-x, +-y, +-z of the raw
axes, and rotations about the vertical) does not determine the accelerometer's cross-axis terms from unknown
directions (its poses are only three axes): as imucal does, the poses are then taken as the exact axes of the
box, whose frame replaces the gauge, and the result says so (``extra.frame``).

When the motions carry no information on the gyros (no motions, or none joined to a pose and no angle known),
the accelerometer alone is solved, and the result and the console say so.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.stats import chi2

from benchctl.calib import strapdown as sd
from benchctl.calib.experiment import NotObservable, as_experiment, poses_and_motions
from benchctl.calib.model import Calibration
from benchctl.calib.noise import white_sigma
from benchctl.calib.sanity import RESIDUAL_RATIO_MAX, ResultRejected
from benchctl.calib.multipos_model import MotionData, Model, PoseData, State, earth_up

MIN_POSE_SAMPLES = 10
AXIS_DEG = 10.0  # a rotation given an angle or axis whose integrated rate is within this of the vertical is about it
FERRARIS_AXIS_DEG = 15.0  # poses within this of +-x, +-y, +-z of the raw axes make a Ferraris plan
BOX_SIGMA_RAD = 1e-3  # a Ferraris plan's box: its faces square and flat to this (1 sigma); scaled up by the data
SIGMA_FLOOR = 1e-12
SCALE_SEARCH_MOTIONS = 8  # motions joining two poses that the start's gyro-scale search integrates
GROUP_TEST = 0.99  # chi-square quantile above which a residual group's noise is scaled to its residuals
TRANSPORT_SCALE_LIMIT = 5.0  # motions between poses whose residuals exceed the noise this many times are not used
# the honesty bound of a motion group: its whitened RMS per degree of freedom at the gyro's own white noise (a
# motion's residual is the integrated angle error; in per-sample rate terms 5x over a motion of n >= 20 samples is
# stricter than the poses' 1.5, sqrt(1 + (5^2 - 1) / n) <= 1.5, and it is where transports are already dropped)
MOTION_RATIO_MAX = TRANSPORT_SCALE_LIMIT
# the model's own resolution per sample (sampled-rate integration, the poses' transients): residuals below it are no
# evidence against the fit. 1e-6 m/s^2 and 1e-8 rad/s per sample are 2-3 orders below the white noise of any real
# accelerometer or gyro (navigation grade at 100 Hz: ~1e-4 m/s^2, ~1e-6 rad/s); only noise-free simulations meet it
RESOLUTION_SI = np.array([1e-6, 1e-6, 1e-6, 1e-8, 1e-8, 1e-8])
# through a motion the strapdown integration of the sampled rate (100 Hz, a hand-like motion of ~1 s) misses the
# path by what a gyro noise of ~2e-5 rad/s per sample would (noise-free simulations); MEMS and tactical gyros at
# 100 Hz show 1e-4 rad/s and more per sample: the motion groups are judged at the gyro noise floored here
MOTION_RESOLUTION_RAD_S = 1e-5
MIN_REDUNDANCY = 1.0  # degrees of freedom a motion group must leave over for its residuals to be judged


class MultiposResult:
    """What the fit leaves besides the Calibration: model, state, noise, residual diagnostics."""

    def __init__(self, model, state, r, J, cov_x, notes):
        self.model, self.state, self.r, self.J, self.cov_x, self.notes = model, state, r, J, cov_x, notes


# ----------------------------------------------------------------------------------------------- structure
def _union(parent, a, b):
    def root(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x
    ra, rb = root(a), root(b)
    if ra != rb:
        parent[max(ra, rb)] = min(ra, rb)


def _roots(parent):
    out = []
    for x in range(len(parent)):
        while parent[x] != parent[parent[x]]:
            parent[x] = parent[parent[x]]
        out.append(parent[x])
    return out


def build(exp, S_f0: np.ndarray, b_f0: np.ndarray, offset_f=np.zeros(3), offset_w=np.zeros(3)):
    """Poses, motions and nodes of the model from the experiment (see the model's docstring), with the roles of
    the motions decided on the data calibrated by the start (S_f0, b_f0; the gyro by its rest rate only):

    * about the vertical: on a vertical shaft; or a rotation given an angle or an axis whose integrated rate
      points within AXIS_DEG of the vertical (the adjacent pose's gravity direction, else its own mean
      specific force): W = phi d, the poses at its ends share d;
    * transport: any other motion between two poses (the Tedaldi residual);
    * angle: an isolated rotation with a known angle about an unknown axis (only its size counts);
    * otherwise the motion is not used (a note says so).
    The model's data are the raw samples less ``offset_f`` and ``offset_w`` (module docstring of ``prepare``).
    Returns (poses, motions, n_nodes, notes, pose segments)."""
    poses_seg, motions_seg = poses_and_motions(exp)
    notes = []
    short = [p for p in poses_seg if p.n < MIN_POSE_SAMPLES]
    if short:
        raise NotObservable(f"{short[0].describe()}: only {short[0].n} samples; a pose needs at least "
                            f"{MIN_POSE_SAMPLES}")
    n_pose = len(poses_seg)
    up = [_unit(S_f0 @ exp.accel[p.samples].mean(axis=0) + b_f0) for p in poses_seg]
    rest = np.average([exp.gyro[p.samples].mean(axis=0) for p in poses_seg], axis=0,
                      weights=[p.n for p in poses_seg])
    kinds = []
    for mo in motions_seg:
        ends = [up[p] for p in (mo.before, mo.after) if p is not None]
        vertical_ref = ends[0] if ends else _unit(S_f0 @ exp.accel[mo.samples].mean(axis=0) + b_f0)
        W = sd.trapezoid_weights(exp.t[mo.samples]) @ (exp.gyro[mo.samples] - rest)
        along = abs(_unit(W) @ vertical_ref) if np.any(W) else 0.0
        vertical = mo.about_vertical or ((mo.angle is not None or mo.axis is not None)
                                         and along > np.cos(np.radians(AXIS_DEG)))
        if vertical:
            kinds.append("vertical")
        elif mo.before is not None and mo.after is not None:
            kinds.append("transport")
        elif mo.angle is not None:
            kinds.append("angle")
        else:
            kinds.append(None)
            notes.append(f"{mo.describe(exp)}: not used (no pose on both sides, no known angle, not about the "
                         "vertical)")
    # nodes: poses joined by a rotation about the vertical share their gravity direction
    parent = list(range(n_pose + len(motions_seg)))
    for m, (mo, kind) in enumerate(zip(motions_seg, kinds)):
        if kind != "vertical":
            continue
        ends = [p for p in (mo.before, mo.after) if p is not None]
        for p in ends:
            _union(parent, n_pose + m, p)
    roots = _roots(parent)
    used = sorted({roots[p] for p in range(n_pose)} | {roots[n_pose + m] for m, k in enumerate(kinds)
                                                       if k == "vertical"})
    node_of = {r: i for i, r in enumerate(used)}
    poses = []
    for p, seg in enumerate(poses_seg):
        _, f, w = exp.samples(seg)
        poses.append(PoseData(f.mean(axis=0) - offset_f, w.mean(axis=0) - offset_w, seg.n, node_of[roots[p]]))
    motions = []
    for m, (mo, kind) in enumerate(zip(motions_seg, kinds)):
        if kind is None:
            continue
        t, y_f, y_w = exp.t[mo.samples], exp.accel[mo.samples], exp.gyro[mo.samples]
        node = node_of[roots[n_pose + m]] if kind == "vertical" else None
        own = kind == "vertical" and mo.before is None and mo.after is None
        motions.append(MotionData(kind, t, y_w - offset_w, y_f - offset_f, mo.angle, node=node, before=mo.before,
                                  after=mo.after, own_node=own, axis0=mo.axis))
    return poses, motions, len(used), notes, poses_seg


# ----------------------------------------------------------------------------------------------- start
def sphere_fit(points: np.ndarray, weights: np.ndarray, g: float):
    """S_f = s I, b_f from |y - c| = rho through the raw accelerometer means (algebraic least squares:
    |y|^2 = 2 c.y + rho^2 - |c|^2); s = g / rho, b_f = -s c. Falls back to the centre 0 with too few points."""
    w = np.sqrt(weights)
    if len(points) >= 4:
        A = np.column_stack([2 * points, np.ones(len(points))]) * w[:, None]
        sol, *_ = np.linalg.lstsq(A, (points**2).sum(axis=1) * w, rcond=None)
        c = sol[:3]
        rho2 = sol[3] + c @ c
        if rho2 > 0 and np.linalg.matrix_rank(A, tol=1e-9 * np.abs(A).max()) == 4:
            s = g / np.sqrt(rho2)
            return s * np.eye(3), -s * c
    rho = float(np.average(np.linalg.norm(points, axis=1), weights=weights))
    return (g / rho) * np.eye(3), np.zeros(3)


def _scale_error(s: float, model: Model, st: State, rest: np.ndarray) -> float:
    """Sum of squared angle errors (rad^2) of the motions with gyro scale s (bias from the rest rate)."""
    total = 0.0
    transport = [mo for mo in model.motions if mo.kind == "transport"][:SCALE_SEARCH_MOTIONS]
    if transport:
        R = sd.net_rotations([s * (mo.y_w - rest) for mo in transport], [mo.t for mo in transport])
        for mo, Rk in zip(transport, R):
            di, dj = st.d[model.poses[mo.before].node], st.d[model.poses[mo.after].node]
            total += float(np.arccos(np.clip((Rk.T @ di) @ dj, -1.0, 1.0)) ** 2)
    for mo in model.motions:
        if mo.kind != "transport" and mo.angle is not None:
            total += float((np.linalg.norm(s * (mo.weights @ (mo.y_w - rest))) - abs(mo.angle)) ** 2)
    return total


def gyro_scale_search(model: Model, st: State, rest: np.ndarray) -> float:
    """The gyro scale s (rad/s per raw unit, S_w = s I) of the start: from the known angles directly when there
    are any, else a log-spaced grid over the range the raw rotation angles allow, then a bounded refinement."""
    raw_angles, ratios = [], []
    for mo in model.motions:
        W_raw = np.linalg.norm(mo.weights @ (mo.y_w - rest))
        raw_angles.append(mo.weights @ np.linalg.norm(mo.y_w - rest, axis=1))
        if mo.angle is not None and W_raw > 0:
            ratios.append(abs(mo.angle) / W_raw)
    if ratios and not any(mo.kind == "transport" for mo in model.motions):
        return float(np.median(ratios))
    scale = np.median(raw_angles)
    grid = np.geomspace(0.02 / scale, 50.0 / scale, 40) if not ratios else np.median(ratios) * np.geomspace(
        0.5, 2.0, 41)
    costs = [_scale_error(s, model, st, rest) for s in grid]
    k = int(np.argmin(costs))
    lo, hi = np.log(grid[max(k - 1, 0)]), np.log(grid[min(k + 1, len(grid) - 1)])
    res = minimize_scalar(lambda x: _scale_error(np.exp(x), model, st, rest), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-4})
    return float(np.exp(res.x))


def initial_state(model: Model, S_f0, b_f0, s_w: float, rest: np.ndarray, gyro=None) -> State:
    """The nuisance parameters from the data with a calibration: node directions from the accelerometer means,
    angles and axes from the integrated rate. The gyro is S_w = s_w I with the bias from the rest rate ``rest``,
    or ``gyro`` = (S_w, b_w, G)."""
    acc = np.zeros((model.n_nodes, 3))
    for p in model.poses:
        acc[p.node] += p.n * (S_f0 @ p.mean_f + b_f0)
    for mo in model.motions:
        if mo.own_node:
            acc[mo.node] += mo.n * (S_f0 @ mo.mean_f + b_f0)
    d = acc / np.linalg.norm(acc, axis=1, keepdims=True)
    S_w0, b_w0, G0 = (s_w * np.eye(3), -s_w * rest, np.zeros((3, 3))) if gyro is None else gyro
    st = State(np.array(S_f0, float), np.array(b_f0, float), np.array(S_w0, float), np.array(b_w0, float),
               np.array(G0, float), d, {}, {})
    for m, mo in enumerate(model.motions):
        W = st.S_w @ mo.A + st.b_w * mo.T
        if mo.kind == "vertical" and mo.angle is None:
            st.phi[m] = float(W @ d[mo.node])
        if mo.kind == "angle":
            a = W / np.linalg.norm(W) * np.sign(mo.angle)
            st.axis[m] = a
    return st


# ----------------------------------------------------------------------------------------------- fit
def levenberg_marquardt(model: Model, st: State, max_iter: int = 100, tol: float = 1e-6):
    """Minimise |r|^2 over the model's parameters from ``st`` (Jacobi-scaled LM steps); converged when the
    Gauss-Newton step predicts a chi-square drop below ``tol`` (every parameter then moves by far less than its
    sigma). Returns (state, r, J, converged, iterations)."""
    r, J = model.evaluate(st)
    cost = float(r @ r)
    lam = 1e-6
    for it in range(1, max_iter + 1):
        A, g = J.T @ J, J.T @ r
        D = np.sqrt(np.diag(A))
        D[D == 0] = 1.0
        As, gs = A / np.outer(D, D), g / D
        eye = np.eye(len(D))
        gauss_newton = np.linalg.lstsq(As, gs, rcond=1e-13)[0]
        if float(gs @ gauss_newton) < tol:
            return st, r, J, True, it
        while True:
            dx = -np.linalg.solve(As + lam * eye, gs) / D
            trial = model.retract(st, dx)
            r1, J1 = model.evaluate(trial)
            cost1 = float(r1 @ r1)
            if np.isfinite(cost1) and cost1 <= cost:
                break
            lam *= 10.0
            if lam > 1e12:
                return st, r, J, False, it
        st, r, J, cost = trial, r1, J1, cost1
        lam = max(lam / 10.0, 1e-12)
    return st, r, J, False, max_iter


WEAK_INFLATION = 1e4  # variance inflation (scaled Fisher information) beyond which a parameter is undetermined


def _rank_problems(model: Model, J: np.ndarray) -> list[str]:
    """Names of the parameter groups the plan does not determine: a component in the numerical null space of
    the Fisher information, or a variance inflation above WEAK_INFLATION (with the information scaled to a unit
    diagonal, diag(F^-1) is how much worse a parameter's bound is than with every other one known; beyond 1e4
    the data determine it only through a near-cancellation, e.g. a Ferraris plan's accelerometer cross-axis
    terms, second-order in the poses' small tilts)."""
    D = np.linalg.norm(J, axis=0)
    D[D == 0] = 1.0
    F = (J / D).T @ (J / D)
    ev, V = np.linalg.eigh(F)
    null = ev < 1e-10 * ev[-1]
    share = (V[:, null] ** 2).sum(axis=1)
    keep = ~null
    inflation = ((V[:, keep] ** 2) / ev[keep]).sum(axis=1)
    bad = (share > 1e-3) | (inflation > WEAK_INFLATION)
    out = []
    for key, cols in model.cols.items():
        if np.any(bad[cols]):
            n = cols.stop - cols.start
            out.append(model.names[cols.start].rsplit(" ", 1)[0] if n > 1 else model.names[cols.start])
    return list(dict.fromkeys(out))


def _ferraris_axes(poses: list[PoseData], motions: list[MotionData], S_f0, b_f0):
    """For a Ferraris plan: node -> the +-x, +-y, +-z axis it points along (all six present among the poses, each
    node within FERRARIS_AXIS_DEG of one); None otherwise."""
    up: dict[int, list] = {}
    for p in poses:
        up.setdefault(p.node, []).append(S_f0 @ p.mean_f + b_f0)
    for mo in motions:
        if mo.own_node:
            up.setdefault(mo.node, []).append(S_f0 @ mo.mean_f + b_f0)
    out, seen = {}, set()
    for node, vectors in up.items():
        u = _unit(np.mean(vectors, axis=0))
        i = int(np.argmax(np.abs(u)))
        if np.degrees(np.arccos(min(1.0, abs(u[i])))) > FERRARIS_AXIS_DEG:
            return None
        out[node] = np.sign(u[i]) * np.eye(3)[i]
        if any(p.node == node for p in poses):
            seen.add((i, np.sign(u[i])))
    return out if len(seen) == 6 else None


class Prepared:
    """The model of an experiment, its start and the structural decisions (frame, gyro, g-sensitivity)."""

    def __init__(self, exp, model: Model, start: State, frame: str, notes: list[str], rest: np.ndarray,
                 poses_seg=()):
        self.exp, self.model, self.start, self.frame, self.notes, self.rest = exp, model, start, frame, notes, rest
        self.poses_seg = list(poses_seg)  # the experiment's pose segments, in the model's pose order


def prepare(recording, gauge: str = "symmetric", g_sensitivity="auto", sigma=None, drift=False,
            transport: bool = True) -> Prepared:
    """Build the model of a recording and its start from the data (module docstring, steps 1-2), deciding:
    the frame (the gauge, or a Ferraris plan's box), whether the motions observe the gyros, whether the
    g-sensitivity is estimated (True, False or 'auto': when the plan observes it). ``sigma``: (sigma_f,
    sigma_w) white noise per sample (3-vectors or scalars) instead of the poses' scatter. ``transport``: False
    leaves out the motions between poses that are not rotations about the vertical."""
    exp = as_experiment(recording)
    g = float(exp.site.gravity)
    poses_seg, _ = poses_and_motions(exp)
    if len(poses_seg) < 4:
        raise NotObservable(f"{len(poses_seg)} static pose(s): the accelerometer's 9 parameters need at least 9 "
                            "distinct poses (or a Ferraris set of six along +-x, +-y, +-z)")
    means = np.array([exp.accel[p.samples].mean(axis=0) for p in poses_seg])
    counts = np.array([p.n for p in poses_seg], float)
    S_f0, b_f0 = sphere_fit(means, counts, g)
    # the model works on raw samples less fixed offsets (the sphere's centre, the rest rate), so that a matrix
    # and its bias do not trade against each other on raw counts far from zero; the result is moved back
    offset_f = -np.linalg.solve(S_f0, b_f0)
    offset_w = np.average([exp.gyro[p.samples].mean(axis=0) for p in poses_seg], axis=0, weights=counts)
    poses, motions, n_nodes, notes, poses_seg = build(exp, S_f0, b_f0, offset_f, offset_w)
    b_f0 = np.zeros(3)
    if not transport:
        motions = [mo for mo in motions if mo.kind != "transport"]
    sigma_f, sigma_w = _pose_noise(exp, poses_seg) if sigma is None else (
        np.broadcast_to(np.asarray(sigma[0], float), 3).copy(), np.broadcast_to(np.asarray(sigma[1], float), 3).copy())
    rest = np.average([p.mean_w for p in poses], axis=0, weights=[p.n for p in poses])
    common = dict(gravity=g, sigma_f=sigma_f, sigma_w=sigma_w, earth_up_rad_s=earth_up(exp.site), drift=drift)
    pose_times = [float(exp.t[p.samples].mean()) for p in poses_seg]
    t_ref = float(np.average(pose_times, weights=[p.n for p in poses_seg]))

    def make(gyro, G, box=None, use=motions):
        m = Model(poses, use if gyro else [], n_nodes, gauge="box" if box else gauge, g_sensitivity=G,
                  gyro=gyro, box_axes=box or {}, box_sigma_rad=BOX_SIGMA_RAD, offset_f=offset_f,
                  offset_w=offset_w, **common)
        m.set_reference_time(t_ref, pose_times)
        return m

    for mo in motions:  # a known angle about the vertical: its sense from the data (a gyro reads + for +)
        if mo.kind == "vertical" and mo.angle is not None:
            d = S_f0 @ np.mean([p.mean_f for p in poses if p.node == mo.node] or [mo.mean_f], axis=0) + b_f0
            sense = np.sign((mo.A - rest * mo.T) @ d) or 1.0
            if sense != np.sign(mo.angle):
                notes.append(f"a rotation given {np.degrees(mo.angle):+.1f} deg turned the other way about the "
                             "vertical (by its gyro): its angle is taken as "
                             f"{np.degrees(sense * abs(mo.angle)):+.1f} deg")
            mo.angle = float(sense * abs(mo.angle))
    gyro = bool(motions)
    frame, fixed = gauge, None
    model = make(gyro, False)
    s_w = gyro_scale_search(model, initial_state(model, S_f0, b_f0, 1.0, rest), rest) if gyro else 1.0
    st0 = initial_state(model, S_f0, b_f0, s_w, rest)
    problems = _rank_problems(model, model.evaluate(st0)[1])
    if any(p.startswith("accelerometer") for p in problems):
        fixed = _ferraris_axes(poses, motions, S_f0, b_f0)
        if fixed is None:
            raise NotObservable("the poses do not determine the accelerometer: " + ", ".join(problems) +
                                " (add poses in other orientations: at least 9 distinct, or a Ferraris set)")
        frame = "box"
        notes.append("Ferraris plan: the poses are taken to lie along +-x, +-y, +-z of a box square to "
                     f"{BOX_SIGMA_RAD:g} rad (1 sigma; imucal's assumption, which alone fixes the accelerometer's "
                     "cross-axis terms here); the result is that frame moved to the gauge")
        model = make(gyro, False, fixed)
        st0 = initial_state(model, S_f0, b_f0, s_w, rest)
        problems = _rank_problems(model, model.evaluate(st0)[1])
    if gyro and problems:
        notes.append("the motions do not determine the gyros (" + ", ".join(problems) + "): accelerometer only")
        model = make(False, False, fixed)
        st0 = initial_state(model, S_f0, b_f0, 1.0, rest)
    if model.gyro and g_sensitivity in (True, "auto"):
        with_G = make(True, True, fixed)
        G_problems = _rank_problems(with_G, with_G.evaluate(st0)[1])
        if not G_problems:
            model = with_G
        elif g_sensitivity is True:
            raise NotObservable("the plan does not determine the gyro g-sensitivity: " + ", ".join(G_problems))
        else:
            notes.append("g-sensitivity not estimated: the plan does not determine it")
    return Prepared(exp, model, st0, frame, notes, rest, poses_seg)


def fit(prep: Prepared, reweight: bool = True):
    """Levenberg-Marquardt from the start, then iteratively reweighted (module docstring, steps 3-4).
    Returns (state, r, J, noise scales, iterations)."""
    model = prep.model
    model.freeze_weights(prep.start)
    st, r, J, converged, iterations = levenberg_marquardt(model, prep.start)
    scales = {}
    for _ in range(5 if reweight else 0):
        changed = _group_scales(model, r, J, scales)
        old = dict(model.whitening)
        model.freeze_weights(st)
        moved = max((np.max(np.abs(model.whitening[k] - old[k])) / np.max(np.abs(old[k])) for k in old),
                    default=0.0)
        if not changed and moved < 1e-3:
            break
        model.group_scale = dict(scales)
        st, r, J, converged, iterations = levenberg_marquardt(model, st)
    if not converged:
        raise NotObservable(f"the multi-position fit did not converge in {iterations} iterations (check the "
                            "segments: a pose that is not at rest, or a rotation that is not what it says)")
    return st, r, J, scales, iterations


def solve_multipos(recording, gauge: str = "symmetric", g_sensitivity="auto", drift=False, details=False):
    """Calibrate a recording of poses and motions (or a turntable recording, its stops taken as poses); returns
    a Calibration (method 'multipos') in ``gauge`` with the covariance of the inverse Fisher information (and
    the Prepared model with ``details``, for the bound at another point: ``multipos_crlb.bound``).

    g_sensitivity: True, False or 'auto' (estimated when the plan observes it); drift: the biases drift linearly
    in time (reported at the poses' mean time, the rates in ``extra``). Raises NotObservable when the plan cannot
    determine the accelerometer."""
    t0 = time.perf_counter()
    prep = prepare(recording, gauge, g_sensitivity, drift=drift)
    st, r, J, scales, iterations = fit(prep)
    excess = scales.get("transport", 1.0)
    if excess > TRANSPORT_SCALE_LIMIT and any(mo.kind != "transport" for mo in prep.model.motions):
        # the motions between poses disagree with the gyro's noise by far more than noise: a model failure
        # (motions faster than the gyro's sampling resolves, beyond its range, ...), not information
        alt = prepare(recording, gauge, g_sensitivity, drift=drift, transport=False)
        if alt.model.gyro:
            prep = alt
            st, r, J, scales, iterations = fit(prep)
            prep.notes.append(f"the motions between poses disagree with the gyro noise {excess:.0f} times over "
                              f"(above {TRANSPORT_SCALE_LIMIT:g}: faster than the gyro's sampling resolves, or beyond "
                              "its range?): not used; the rotations about the vertical determine the gyro")
    check = check_result(prep, st, r, J, scales)
    cov_x = _inverse_fisher(J)
    cal = _calibration(prep.exp, prep.model, st, r, cov_x, gauge, prep.frame, prep.notes, scales, iterations,
                       time.perf_counter() - t0)
    cal.extra["result_check"] = check
    return (cal, prep) if details else cal


def state_from_calibration(prep: Prepared, cal: Calibration) -> State:
    """The model's state for a given calibration (e.g. a simulator's truth): the calibration moved to the
    model's frame (its gauge, or for a Ferraris box the rotation that puts the poses on their axes), the
    nuisance parameters from the data."""
    model = prep.model
    if model.gauge == "box":
        from scipy.spatial.transform import Rotation

        nodes = [k for k in sorted(model.box_axes) if any(p.node == k for p in model.poses)]
        u = np.array([_unit(cal.S_f @ (np.mean([p.mean_f for p in model.poses if p.node == k], axis=0)
                                        + model.offset_f) + cal.b_f) for k in nodes])
        U = Rotation.align_vectors(np.array([model.box_axes[k] for k in nodes]), u)[0].as_matrix()
        cal = cal.rotated(U)
    else:
        cal = cal.in_gauge(model.gauge)
    G = np.zeros((3, 3)) if cal.G is None else cal.G
    b_f = cal.b_f + cal.S_f @ model.offset_f  # the biases of the offset raw data
    b_w = cal.b_w + cal.S_w @ model.offset_w
    return initial_state(model, cal.S_f, b_f, 1.0, prep.rest, gyro=(cal.S_w, b_w, G))


def _unit(v):
    return v / np.linalg.norm(v)


def _inverse_fisher(J: np.ndarray) -> np.ndarray:
    A = J.T @ J
    D = np.sqrt(np.diag(A))
    D[D == 0] = 1.0
    return np.linalg.inv(A / np.outer(D, D)) / np.outer(D, D)


def _pose_scatter(exp, poses_seg):
    """(sum of squared deviations from each pose's mean, their degrees of freedom, the pieces (n, 6) at rest)
    per channel (accelerometer 3, gyro 3), pooled over the poses."""
    pieces = [np.hstack(exp.samples(p)[1:]) for p in poses_seg]
    ss = sum(((y - y.mean(axis=0)) ** 2).sum(axis=0) for y in pieces)
    return ss, sum(len(y) - 1 for y in pieces), pieces


def _pose_noise(exp, poses_seg):
    """Per-channel white-noise std (accel 3, gyro 3) pooled over the scatter inside the poses."""
    ss, dof, _ = _pose_scatter(exp, poses_seg)
    sigma = np.maximum(np.sqrt(ss / max(dof, 1)), SIGMA_FLOOR)
    return sigma[:3], sigma[3:]


def _group_chi2(model: Model, r, J) -> dict:
    """Per residual group (chi-square at the current noise scales, degrees of freedom: rows minus the trace of
    the hat matrix over them, at least 1; that redundancy itself, which may be near 0)."""
    A = J.T @ J
    D = np.sqrt(np.diag(A))
    D[D == 0] = 1.0
    Js = J / D
    H_diag = np.einsum("ij,jk,ik->i", Js, np.linalg.pinv(Js.T @ Js, hermitian=True), Js)
    out = {}
    for name, rows in model.groups().items():
        if len(rows):
            redundancy = len(rows) - float(H_diag[rows].sum())
            out[name] = (float(r[rows] @ r[rows]), max(redundancy, 1.0), redundancy)
    return out


CHANNELS = ("accelerometer x", "accelerometer y", "accelerometer z", "gyroscope x", "gyroscope y", "gyroscope z")


def check_result(prep: Prepared, st: State, r, J, scales: dict) -> dict:
    """The multi-position result's residuals against the noise the recording shows (module docstring, step 6);
    returns the figures (``extra.result_check``), raises ResultRejected naming the channel or group that fails.

    Per pose sample the residual is y - yhat (yhat the fitted pose mean), so its mean square over the poses is
    (scatter about the means + sum n (ybar - yhat)^2) / N, compared with the white noise of first differences
    inside the poses (``noise.white_sigma``, the sanity test's noise at rest). A motion group's ratio is
    sqrt(chi^2 / dof) with its residuals whitened by the gyro's own noise (the variance components undone)."""
    model = prep.model
    ss, _, pieces = _pose_scatter(prep.exp, prep.poses_seg)
    n_total = sum(len(y) for y in pieces)
    # the white noise, floored at the model's resolution (RESOLUTION_SI) in raw units through the fitted scales
    raw_per_si = 1.0 / np.concatenate([np.linalg.norm(st.S_f, axis=0), np.linalg.norm(st.S_w, axis=0)])
    white = np.maximum(white_sigma(pieces), RESOLUTION_SI * raw_per_si)
    misfit_f, misfit_w = model.pose_misfit_ss(r)
    misfit = np.concatenate([misfit_f.sum(axis=0), misfit_w.sum(axis=0) if misfit_w is not None else np.zeros(3)])
    n_ch = 6 if model.gyro else 3
    resid = np.sqrt((ss + misfit) / n_total)[:n_ch]
    ratio = resid / white[:n_ch]
    groups = _group_chi2(model, r, J)
    # at the gyro noise of the model (the variance components undone), floored at MOTION_RESOLUTION_RAD_S
    sigma_w = np.asarray(model.sigma_w, float)
    to_floor = float(np.max(sigma_w / np.maximum(sigma_w, MOTION_RESOLUTION_RAD_S * raw_per_si[3:])))
    # a group the fit matches exactly (redundancy under MIN_REDUNDANCY: a Ferraris plan's three rotations fix the
    # gyro's nine terms) has no residual to judge: said in the figures, not tested
    motion = {name: to_floor * float(np.sqrt(chi * scales.get(name, 1.0) ** 2 / dof))
              for name, (chi, dof, red) in groups.items()
              if name in ("rotation", "transport") and red >= MIN_REDUNDANCY}
    untested = [name for name, (_, _, red) in groups.items()
                if name in ("rotation", "transport") and red < MIN_REDUNDANCY]
    means = {name: float(np.sqrt(chi * scales.get(name, 1.0) ** 2 / dof)) for name, (chi, dof, _) in groups.items()
             if name.startswith("pose")}
    out = {"test": f"per channel residual RMS per pose sample / white noise in the poses <= {RESIDUAL_RATIO_MAX:g}; "
                   f"per motion group whitened RMS per degree of freedom at the gyro noise <= {MOTION_RATIO_MAX:g}",
           "ratio": ratio.tolist(), "residual_std": resid.tolist(), "white_noise_std": white[:n_ch].tolist(),
           "motion_ratio": motion, "pose_mean_ratio": means,
           "untested": [f"{name}: no redundancy (the fit matches it exactly)" for name in untested],
           "resolution": {"pose_si": RESOLUTION_SI.tolist(), "motion_rad_s": MOTION_RESOLUTION_RAD_S}}
    worst = int(np.argmax(ratio))
    if ratio[worst] > RESIDUAL_RATIO_MAX:
        raise ResultRejected(
            f"multipos: the residuals do not match the noise the poses show ({CHANNELS[worst]}: residual RMS "
            f"{resid[worst]:.3g} per sample against {white[worst]:.3g} white noise, {ratio[worst]:.2f}x; bound "
            f"{RESIDUAL_RATIO_MAX:g}x): a pose that is not at rest, or a segment that is not what it says; no "
            "calibration written")
    for name, value in motion.items():
        if value > MOTION_RATIO_MAX:
            raise ResultRejected(
                f"multipos: the {name} residuals disagree with the gyro noise integrated through each motion "
                f"{value:.3g}x (RMS per degree of freedom; bound {MOTION_RATIO_MAX:g}x): a motion that is not what "
                "its segment says (angle, axis, times), a gyro out of step with the accelerometer, or motions "
                "faster than the gyro's sampling resolves; no calibration written")
    return out


def _group_scales(model: Model, r, J, scales: dict) -> bool:
    """Update the noise multipliers of residual groups whose chi-square exceeds its GROUP_TEST point
    (:func:`_group_chi2`). Returns whether any changed by > 2 %."""
    changed = False
    for name, (chi, dof, _) in _group_chi2(model, r, J).items():
        old = scales.get(name, 1.0)
        if chi > chi2.ppf(GROUP_TEST, dof) or old > 1.0:
            new = old * np.sqrt(max(chi / dof, 1.0 / old**2))
            if abs(new / old - 1.0) > 0.02:
                scales[name] = new
                changed = True
    return changed


def _calibration(exp, model: Model, st: State, r, cov_x, gauge, frame, notes, scales, iterations, seconds):
    D = model.output_jacobian()
    cov = D @ cov_x @ D.T
    rows = model.groups()
    rms = {name: float(np.sqrt(np.mean(r[idx] ** 2))) for name, idx in rows.items() if len(idx)}
    residual_f = []
    for p in model.poses:
        residual_f.append(np.linalg.norm(st.S_f @ p.mean_f + st.b_f) - model.gravity)
    extra = {
        "frame": frame, "notes": notes, "gyroscope_calibrated": model.gyro,
        "g_sensitivity_estimated": model.g_sensitivity,
        "poses": len(model.poses), "motions": {k: sum(m.kind == k for m in model.motions)
                                               for k in ("vertical", "transport", "angle")},
        "noise_std": {"accelerometer_m_s2_raw": model.sigma_f, "gyroscope_rad_s_raw": model.sigma_w},
        "whitened_rms": rms, "noise_scale": scales, "iterations": iterations, "solve_time_s": seconds,
        "earth_rate_modelled": bool(model.earth_up_rad_s),
    }
    if model.drift:
        extra["bias_drift"] = {"accelerometer_m_s2_per_s": st.k_f.tolist(), "gyroscope_rad_s_per_s": st.k_w.tolist(),
                               "reference_time_s": float(model.t_ref)}
    S_f, b_f, S_w, b_w, G = model.calibration_of(st)
    if not model.gyro:
        S_w, b_w = np.eye(3), np.zeros(3)
    # the output vector is Calibration's (S_f, b_f, S_w, b_w[, G]): G and its block of the covariance go in
    cal = Calibration(S_f=S_f, b_f=b_f, S_w=S_w, b_w=b_w, G=G if model.g_sensitivity else None,
                      gauge="symmetric" if frame == "symmetric" else
                      gauge, method="multipos", covariance=cov if model.gyro else None,
                      residuals={"accel_norm_rms_m_s2": float(np.sqrt(np.mean(np.square(residual_f))))},
                      extra=extra)
    if not model.gyro:
        std = np.sqrt(np.clip(np.diag(cov), 0, None))
        cal.S_f_std, cal.b_f_std = std[0:9].reshape(3, 3), std[9:12]
    if frame == "box" or (frame != gauge):
        cal = cal.in_gauge(gauge)
    return cal
