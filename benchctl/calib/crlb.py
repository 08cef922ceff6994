"""Cramer-Rao lower bound of J1-J3 for a planned procedure or a recording (algorithms.md section 6).

The Fisher information is that of the time-domain model the ML solver fits (``batch_model.py``), white
Gaussian noise on the raw samples: F = sum over segments of J_k^T Sigma^-1 J_k, accumulated segment by segment.
The parameterisation already fixes the gauge (K_f in the gauge's 6-dimensional subspace) and the per-mounting
null direction (no mounting rotation about the shaft), so an adequate plan gives a full-rank F; any null
direction left is a deficiency of the plan and is named in words.

The bound on the calibration follows by marginalising the nuisance parameters (the calibration block of F^-1,
or of the pseudo-inverse restricted to the observable subspace), mapping to model.py's parameter vector
(S_f, b_f, S_w, b_w) by the delta method, and removing the gauge as the Monte Carlo comparison does: to first
order the Procrustes alignment of DESIGN.md section 7 projects the errors off the three frame-rotation
directions (S -> S + [e x] S, b -> b + [e x] b) in the Frobenius metric over [S_f S_w]. J1, J2, J3 are then
the root mean of the bound variances of the scale factors, the misalignments and the biases: the expected
value of the J's of ``model.j_metrics`` for an efficient estimator.

Weak observability: with F scaled to unit diagonal, diag(F^-1) is each parameter's variance inflation: how
much worse its bound is than if every other parameter were known. A parameter is reported as weakly
observable when its inflation exceeds WEAK_INFLATION (its 1-sigma is more than 100x the known-others value:
the data determine it only through a near-cancellation with others), unobservable when it has a component in
the numerical null space (eigenvalues below NULL_RTOL times the largest).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from benchctl.calib.batch_model import (
    BatchModel, Segment, State, initial_state, noise_from_differences, segments_from_recording, site_of,
)
from benchctl.calib.experiment import experiment_from_procedure

NULL_RTOL = 1e-10
NULL_FRACTION = 1e-3  # share of a parameter (scaled) in the null space above which it is called unobservable
START_ANGLE_DRAWS = 64
WEAK_INFLATION = 1e4
_OFF = ~np.eye(3, dtype=bool)
_AXES = "xyz"


@dataclass
class CrlbResult:
    """The bound for one plan or recording.

    J: {"accelerometer": {"J1","J2","J3"}, "gyroscope": {...}} (dimensionless, rad, m/s^2 or rad/s; inf when
    unobservable). std: per-entry gauge-free 1-sigma bounds ("scale" 3, "misalignment" 6 in row order
    xy xz yx yz zx zy, "bias" 3) per triad. problems: sentences naming unobservable and weakly observable
    parameters. rank / n_params: of the Fisher information."""

    J: dict
    std: dict
    problems: list[str]
    rank: int
    n_params: int
    condition: float
    sigma_f: np.ndarray
    sigma_w: np.ndarray
    lever_arm: bool
    harmonics: int
    n_samples: int
    unobservable: list[str] = field(default_factory=list)
    weak: list[str] = field(default_factory=list)
    limit_failures: list[str] = field(default_factory=list)  # predicted 1-sigma above a procedure's limits
    covariance: np.ndarray | None = None  # gauge-free, over (vec S_f, b_f, vec S_w, b_w)
    fisher: np.ndarray | None = None
    names: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether every calibration parameter is observable from the plan (and, for ``check_plan``, its
        predicted 1-sigma meets the procedure's limits)."""
        return not self.unobservable and not self.limit_failures

    def to_dict(self) -> dict:
        def num(x):
            return None if not math.isfinite(x) else float(x)

        return {
            "accelerometer": {k: num(v) for k, v in self.J["accelerometer"].items()},
            "gyroscope": {k: num(v) for k, v in self.J["gyroscope"].items()},
            "rank": self.rank, "n_params": self.n_params, "condition": num(self.condition),
            "observable": self.ok, "problems": list(self.problems),
            "sigma_f": np.atleast_1d(self.sigma_f).tolist(), "sigma_w": np.atleast_1d(self.sigma_w).tolist(),
            "lever_arm": self.lever_arm, "harmonics": self.harmonics, "n_samples": self.n_samples,
        }


# ----------------------------------------------------------------------------------------------- gauge removal
def procrustes_projection(S_f, b_f, S_w, b_w, n_out: int = 24) -> np.ndarray:
    """Linear map L (n_out x n_out) removing the first-order Procrustes rotation from an error vector over
    (vec_row S_f, b_f, vec_row S_w, b_w[, r]): e -> e - T (P^T P)^-1 P^T e, with T the rotation generators
    acting on every block and P their restriction to [S_f S_w] (the metric of the alignment)."""
    T = np.zeros((n_out, 3))
    P = np.zeros((n_out, 3))
    for i in range(3):
        E = _skew(np.eye(3)[i])
        col = np.concatenate([(E @ S_f).ravel(), E @ b_f, (E @ S_w).ravel(), E @ b_w, np.zeros(n_out - 24)])
        T[:, i] = col
        P[:, i] = col
        P[9:12, i] = 0.0
        P[21:, i] = 0.0
    return np.eye(n_out) - T @ np.linalg.solve(P.T @ P, P.T)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


# ----------------------------------------------------------------------------------------------- core
def _describe(names: list[str]) -> str:
    return ", ".join(names)


def _human_names(model: BatchModel) -> list[str]:
    """Names of the model's columns in calibration terms (K = S^-1 entries named as the S entries they move)."""
    out = []
    for e in ("xx", "yy", "zz", "xy", "xz", "yz"):  # the gauge coordinates of batch_model.gauge_basis
        out.append(f"accelerometer scale factor {e[0]}" if e[0] == e[1] else f"accelerometer misalignment {e}")
    out += [f"accelerometer bias {a}" for a in _AXES]
    for a in _AXES:
        for b in _AXES:
            out.append(f"gyroscope scale factor {a}" if a == b else f"gyroscope misalignment {a}{b}")
    out += [f"gyroscope bias {a}" for a in _AXES]
    out += [n.replace(" (raw)", "") for n in model.names[21:model.n_lin]]
    out += model.names[model.n_lin:]
    return out


def _advice(unobs: list[str], model: BatchModel) -> list[str]:
    text = " ".join(unobs)
    out = []
    acc_matrix = "accelerometer scale" in text or "accelerometer misalignment" in text
    gyro_matrix = "gyroscope scale" in text or "gyroscope misalignment" in text
    n_mount = len({s.mounting for s in model.segments if s.kind == "spin"})
    if acc_matrix:
        out.append(f"The accelerometer scale factors and misalignments need spins about at least three independent "
                   f"IMU axes (the plan spins {n_mount} mounting(s)): add mountings with the remaining axes along "
                   "the shaft.")
    if "gyroscope bias" in text and gyro_matrix:
        out.append("The gyroscope bias cannot be told apart from the gyroscope scale factors and misalignments: "
                   "the gyros need a fourth independent rotation state - add static stops, reverse a spin or spin "
                   "at a second rate.")
    elif gyro_matrix or "gyroscope bias" in text:
        out.append("The gyroscope triad needs spins about three independent axes plus a stop, a reversed spin or a "
                   "second rate.")
    if "lever arm" in text:
        out.append("The lever arm cannot be separated from the accelerometer bias and the shaft tilt: add stops in "
                   "each mounting, flipped mountings (+x and -x) or a second spin rate, or leave it out.")
    if "tilt" in text and "lever arm" not in text:
        out.append("The shaft tilt cannot be separated from the accelerometer bias: add stops or flipped mountings.")
    if "harmonic" in text:
        out.append("The rate harmonics are not separable in a spin this short: use longer spins or fewer harmonics.")
    return out


def bound_from_model(model: BatchModel, st: State, sigma: np.ndarray) -> CrlbResult:
    """The bound at one parameter point ``st`` with per-channel noise ``sigma`` (accel 3, gyro 3)."""
    return bound_from_fisher(model, st, model.normal_equations(st, sigma)[0], sigma)


def bound_from_fisher(model: BatchModel, st: State, A: np.ndarray, sigma: np.ndarray,
                      extra_fishers: list[np.ndarray] = ()) -> CrlbResult:
    """The bound from a Fisher information A at ``st``. With ``extra_fishers`` (other draws of the same plan)
    the reported variances are the mean over A and them (the expected bound); rank and problems come from A."""
    D = np.sqrt(np.diag(A))
    names = _human_names(model)
    zero = D == 0
    D[zero] = 1.0
    As = A / np.outer(D, D)
    ev, V = np.linalg.eigh(As)
    null = ev < NULL_RTOL * ev[-1]
    rank = int(np.sum(~null))
    Vo, evo = V[:, ~null], ev[~null]
    Cs = (Vo / evo) @ Vo.T  # pseudo-inverse in scaled coordinates
    C = Cs / np.outer(D, D)
    S_f, b_f, S_w, b_w, r, G = model.calibration_of(st)
    n_out = G.shape[0]
    L = procrustes_projection(S_f, b_f, S_w, b_w, n_out)
    C_free = (L @ G) @ C @ (L @ G).T

    # unobservable parameters: component in the null space (scaled coordinates)
    Vn = V[:, null]
    null_fraction = (Vn**2).sum(axis=1) if Vn.size else np.zeros(len(D))
    null_fraction[zero] = 1.0
    unobs = [names[i] for i in np.flatnonzero(null_fraction > NULL_FRACTION)]
    # output entries moved by a null direction (in the output gauge) have no finite bound; the others keep
    # the bound of the observable subspace
    # (an output entry psi = G_i theta is estimable iff G_i / D is orthogonal to the scaled null space)
    if Vn.size:
        Gs = G / D[None, :]
        norm = np.linalg.norm(Gs, axis=1)
        bad_out = (np.linalg.norm(Gs @ Vn, axis=1) ** 2 > NULL_FRACTION * norm**2) & (norm > 0)
    else:
        bad_out = np.zeros(n_out, bool)
    inflation = np.diag(Cs)
    weak = [names[i] for i in np.flatnonzero((inflation > WEAK_INFLATION) & (null_fraction <= NULL_FRACTION))]

    if len(extra_fishers):
        total = np.diag(C_free).copy()
        for A2 in extra_fishers:
            C2s = Vo @ np.linalg.inv(Vo.T @ (A2 / np.outer(D, D)) @ Vo) @ Vo.T / np.outer(D, D)
            total += np.diag((L @ G) @ C2s @ (L @ G).T)
        C_free_mean = total / (1 + len(extra_fishers))
    else:
        C_free_mean = np.diag(C_free)
    var = np.clip(C_free_mean, 0.0, None)
    std, J = {}, {}
    for triad, (k0, b0) in (("accelerometer", (0, 9)), ("gyroscope", (12, 21))):
        v_mat = var[k0:k0 + 9].reshape(3, 3)
        bad_mat = bad_out[k0:k0 + 9].reshape(3, 3)
        groups = {"scale": (np.diag(v_mat), np.diag(bad_mat)), "misalignment": (v_mat[_OFF], bad_mat[_OFF]),
                  "bias": (var[b0:b0 + 3], bad_out[b0:b0 + 3])}
        std[triad] = {k: np.where(b, np.inf, np.sqrt(v)) for k, (v, b) in groups.items()}
        J[triad] = {j: (math.inf if np.any(groups[k][1]) else float(np.sqrt(np.mean(groups[k][0]))))
                    for j, k in (("J1", "scale"), ("J2", "misalignment"), ("J3", "bias"))}

    problems = []
    if unobs:
        problems.append(f"Unobservable ({len(D) - rank} free combination(s) of the Fisher information): "
                        f"{_describe(unobs)}.")
        problems += _advice(unobs, model)
    if weak:
        problems.append(f"Weakly observable (bound inflated more than {np.sqrt(WEAK_INFLATION):.0f}x by "
                        f"correlation with other parameters): {_describe(weak)}.")
    return CrlbResult(J=J, std=std, problems=problems, rank=rank, n_params=len(D),
                      condition=float(ev[-1] / max(ev[0], 1e-300)), sigma_f=np.asarray(sigma[:3]),
                      sigma_w=np.asarray(sigma[3:]), lever_arm=model.lever_arm, harmonics=model.harmonics,
                      n_samples=sum(s.n for s in model.segments), unobservable=unobs, weak=weak,
                      covariance=C_free, fisher=A, names=names)


# ----------------------------------------------------------------------------------------------- procedures
def _nominal_mounting(axis: str) -> np.ndarray:
    from sim.physics import nominal_mounting  # the simulator's definition of the axes convention

    return nominal_mounting(axis)


def plan_geometry(procedure, harmonics: int = 0):
    """Model segments and the nominal parameter point of a planned procedure: S = I, b = 0, nominal mounting
    frames for the axes, the commanded rates, and the planned table angles of
    ``experiment.experiment_from_procedure`` (carried through every ramp, settle and hold, each mounting
    starting at angle 0). Returns (segments, state)."""
    exp = experiment_from_procedure(procedure)
    fs = exp.sample_rate_hz
    segments, C, phi, omega, theta = [], {}, {}, {}, {}
    mounting_index = {label: p for p, label in enumerate(exp.mountings)}
    for label, p in mounting_index.items():
        axis = exp.mounting_axes.get(label)
        if axis is None:
            name = getattr(procedure.mountings[p], "name", "")
            raise ValueError(f"mounting {p + 1} ({name}): the bound needs the nominal IMU "
                             "axis along the shaft (+x ... -z)")
        C[p] = _nominal_mounting(axis)
    for seg in exp.segments:
        p, n, rate, angle = mounting_index[seg.mounting], seg.n, seg.rate or 0.0, seg.table_angle
        tau = (np.arange(n) - 0.5 * (n - 1)) / fs
        k = len(segments)
        segments.append(Segment(mounting=p, kind=seg.kind, tau=tau, rate_cmd=rate, source_index=k,
                                t_start=float(seg.start), t_end=float(seg.start + (n - 1) / fs)))
        if seg.kind == "spin":
            phi[k], omega[k] = angle + rate * 0.5 * (n - 1) / fs, rate
        else:
            theta[k] = angle
    if not segments:
        raise ValueError("the procedure has no steps")
    st = State(K_f=np.eye(3), c_f=np.zeros(3), K_w=np.eye(3), c_w=np.zeros(3), beta=0.0, r=np.zeros(3),
               C=C, d={}, phi=phi, omega=omega, harm={k: np.zeros((harmonics, 2)) for k in phi}, theta=theta)
    # mountings without a spin: stops with a free gravity direction, taken from the nominal frame
    spin_mountings = {s.mounting for s in segments if s.kind == "spin"}
    for k, s in enumerate(segments):
        if s.kind == "stop" and s.mounting not in spin_mountings:
            c, sn = np.cos(theta[k]), np.sin(theta[k])
            st.d[k] = C[s.mounting] @ np.array([0.0, c, -sn])
    return segments, st


def _start_angles(n_mountings: int, n_draws: int) -> np.ndarray:
    """(n_draws, n_mountings) start angles in [0, 2 pi), independent across mountings and evenly spread
    (a deterministic Halton sequence: the same plan always gives the same bound)."""
    return 2 * np.pi * halton(n_draws + 1, max(n_mountings, 1))[1:, :n_mountings]


_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79, 83, 89, 97)


def halton(n: int, d: int) -> np.ndarray:
    """The first ``n`` points of the unscrambled Halton sequence in [0, 1)^d (point i: the radical inverse of i
    in the d first primes), the points of ``scipy.stats.qmc.Halton(d, scramble=False).random(n)``. Written out
    because importing scipy.stats costs half of ``benchctl crlb`` for 64 points (tests compare the two)."""
    if d > len(_PRIMES):
        raise ValueError(f"halton: at most {len(_PRIMES)} dimensions, got {d}")
    out = np.zeros((n, d))
    for j, base in enumerate(_PRIMES[:d]):
        i = np.arange(n)
        scale = 1.0
        while np.any(i):
            scale /= base
            i, digit = np.divmod(i, base)
            out[:, j] += digit * scale
    return out


def stop_jacobians(model: BatchModel, st: State, k: int, angles: np.ndarray) -> np.ndarray:
    """The raw-model Jacobian of stop ``k`` (one sample, (len(angles), 6, len(columns(k)))) with the table at
    each of ``angles`` (rad; for a stop-only mounting the gravity direction of that angle in the nominal frame)."""
    seg = model.segments[k]
    if k in st.d:  # stop-only mounting: the direction parameterisation is not linear in the angle
        rows = []
        for a in angles:
            st_a = st.copy()
            st_a.d[k] = st.C[seg.mounting] @ np.array([0.0, np.cos(a), -np.sin(a)])
            rows.append(model.jacobian(k, st_a)[0])
        return np.array(rows)

    # a stop's Jacobian row is exactly linear in (1, cos theta, sin theta): three evaluations suffice
    def at(a):
        st_a = st.copy()
        st_a.theta[k] = a
        return model.jacobian(k, st_a)[0]
    J0, Jpi, Jhalf = at(0.0), at(np.pi), at(0.5 * np.pi)
    Ja, Jb = 0.5 * (J0 + Jpi), 0.5 * (J0 - Jpi)
    Jc = Jhalf - Ja
    return Ja + np.cos(angles)[:, None, None] * Jb + np.sin(angles)[:, None, None] * Jc


def crlb_for_procedure(procedure, sigma_f: float = 1e-3, sigma_w: float = 1e-3, lever_arm: bool = False,
                       harmonics: int = 0, gauge: str = "symmetric", earth_rate: bool | None = None,
                       tilt_rad: float = 0.0, g_sensitivity: bool = False,
                       drift: tuple[float, float] | None = None) -> CrlbResult:
    """The bound on J1-J3 for a planned procedure (benchctl.procedure.Procedure or anything with
    sample_rate_hz, site and mountings of steps), before any bench time is spent. sigma_f (m/s^2) and
    sigma_w (rad/s): white noise per sample. lever_arm / harmonics: bound of the extended model that also
    estimates the lever arm / that many rate harmonics per spin. earth_rate: override the procedure's site;
    tilt_rad: shaft elevation at which to evaluate (the plan does not know it; 0 by default).
    g_sensitivity: the bound when G is estimated too; drift: (q_f, q_w) bias random-walk intensities (per
    sqrt(s)): the bound of the drift model (per-segment biases with that random-walk prior, the bias being the
    run's mean; batch_model.BatchModel), on the plan's own clock (ramps, settling and remounts as planned)."""
    segments, st = plan_geometry(procedure, harmonics)
    st.beta = float(tilt_rad)
    site = site_of(procedure)
    if earth_rate is not None:
        site.earth_rate = bool(earth_rate)
    model = BatchModel(segments, site, gauge, lever_arm=lever_arm, harmonics=harmonics,
                       g_sensitivity=g_sensitivity, drift=None if drift is None else tuple(map(float, drift)))
    sigma = np.concatenate([np.broadcast_to(np.asarray(sigma_f, float), 3),
                            np.broadcast_to(np.asarray(sigma_w, float), 3)])
    # The table angle at which a mounting starts is not planned; the stops' gravity directions in the IMU
    # depend on it, and so does the bound. Report the mean bound over START_ANGLE_DRAWS evenly spread start
    # angles per mounting (the spins' information, nearly independent of the phase, is computed once).
    draws = _start_angles(len(procedure.mountings), START_ANGLE_DRAWS)
    fishers = np.broadcast_to(model.normal_equations(st, sigma, kinds=("spin",))[0],
                              (START_ANGLE_DRAWS, model.n_params, model.n_params)).copy()
    wt = 1.0 / sigma
    for k, seg in enumerate(segments):
        if seg.kind != "stop":
            continue
        cols = model.columns(k)
        J = stop_jacobians(model, st, k, st.theta[k] + draws[:, seg.mounting])
        Jw = J * wt[None, :, None]
        fishers[np.ix_(np.arange(START_ANGLE_DRAWS), cols, cols)] += seg.n * np.einsum("dri,drj->dij", Jw, Jw)
    return bound_from_fisher(model, st, fishers[0], sigma, list(fishers[1:]))


def crlb_for_recording(recording, sigma_f: float | None = None, sigma_w: float | None = None,
                       calibration=None, lever_arm: bool = False, harmonics: int = 0,
                       gauge: str = "symmetric", refine: bool = True) -> CrlbResult:
    """The bound for a recorded run: its actual segments and sample times, at the geometry (mounting frames,
    rates, phases, stop angles, tilt) estimated from the data. ``calibration``: the point to evaluate at
    (default: nominal S = I, b = 0, refined by the ML fit of the base model when ``refine``). sigma_f,
    sigma_w: noise per sample; None estimates each channel's from the data."""
    from benchctl.calib.mle import levenberg_marquardt

    segments = segments_from_recording(recording)
    model = BatchModel(segments, site_of(recording), gauge, lever_arm=lever_arm, harmonics=harmonics)
    if calibration is None:
        S_f, b_f, S_w, b_w, r = np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), None
    else:
        cal = calibration.in_gauge(gauge)
        S_f, b_f, S_w, b_w, r = cal.S_f, cal.b_f, cal.S_w, cal.b_w, cal.lever_arm_m
    st = initial_state(model, S_f, b_f, S_w, b_w, r if lever_arm else None)
    sigma_data = noise_from_differences(segments)
    if refine and calibration is None:
        fit = levenberg_marquardt(model, st, sigma_data)
        st = fit.state
        sigma_data = np.sqrt(fit.rss / sum(s.n for s in segments))
    sigma = sigma_data.copy()
    if sigma_f is not None:
        sigma[:3] = sigma_f
    if sigma_w is not None:
        sigma[3:] = sigma_w
    return bound_from_model(model, st, sigma)


def check_plan(procedure, sigma_f: float = 1e-3, sigma_w: float = 1e-3, **options) -> CrlbResult:
    """The bound of a procedure for ``benchctl check``: ``result.ok`` False means the plan cannot calibrate
    (``result.problems`` says why in words); predicted bias 1-sigma above the procedure's ``bias_std``
    limits is added to the problems too (and makes ``ok`` False). A plan that ``auto`` would solve with the
    multi-position solver (spins under two revolutions) gets that model's bound (``multipos_crlb``).
    ``options``: of :func:`crlb_for_procedure` (the model a planned procedure was planned for: lever_arm, ...)."""
    from benchctl.calib.multipos_crlb import bound_for_procedure, procedure_misfit

    if procedure_misfit(procedure):
        result = bound_for_procedure(procedure, sigma_f=sigma_f, sigma_w=sigma_w)
    else:
        result = crlb_for_procedure(procedure, sigma_f=sigma_f, sigma_w=sigma_w, **options)
    limits = getattr(procedure, "limits", None)
    for triad, unit in (("accelerometer", "m/s^2"), ("gyroscope", "rad/s")):
        limit = getattr(getattr(limits, triad, None), "bias_std", None) if limits is not None else None
        if limit is None:
            continue
        worst = float(np.max(result.std[triad]["bias"]))
        if worst > limit:
            result.problems.append(f"The predicted {triad} bias 1-sigma {worst:.3g} {unit} exceeds the limit "
                                   f"bias_std {limit:.3g} {unit}: lengthen the stops and spins.")
            result.limit_failures.append(f"{triad}.bias_std")
    return result


def predict_procedure(procedure, sigma_f: float = 1e-3, sigma_w: float = 1e-3) -> dict:
    """Predicted accuracy of a procedure for ``benchctl check``: the J dict of :func:`check_plan` (inf for
    unobservable quantities)."""
    return check_plan(procedure, sigma_f=sigma_f, sigma_w=sigma_w).J
