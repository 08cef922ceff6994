"""The spectral (FFT) solver of Bolotin & Savin (seed paper section 4; algorithms.md section 2).

Steps (algorithms.md 2.2):
  1. segments come from the recording (steady stops and spins only);
  2. spin rate from the accelerometer spectrum: Hann window, zero padding, parabolic peak, then the
     single-tone ML polish (:func:`spin_rate`);
  3. DC and first-harmonic amplitudes by least squares at that rate (:func:`spin_features`), the paper's
     eq. (7)-(8) peak amplitudes A_p, R_p, I_p, W_p;
  4. the ellipsoid Q = S_f^T S_f from the first harmonics (:func:`fit_ellipsoid`);
  5. the gauge (symmetric root of Q);
  6. spin axes, accelerometer bias, shaft tilt and lever arm (:func:`fit_accel_dc`), iterated on the tilt;
  7. the gyro triad from the spin DC terms and the stops (:func:`fit_gyro`), Earth rate when the site says so.
All of it is algebraic: no initial guess and nothing that can diverge. A final feature-level weighted least
squares (algorithms.md 5.1) started from that closed form combines every feature with its proper weight (the
stops' means carry information on the accelerometer scale that the ellipsoid alone does not use) and gives
the 1-sigma of every parameter from the inverse Fisher information of the features.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.fft
from scipy.optimize import least_squares


from benchctl.calib.experiment import (  # noqa: F401  (shaft_nav, earth_rate_nav: re-exported for callers)
    EARTH_RATE_RAD_S, MIN_REVOLUTIONS, NotObservable, as_experiment, earth_rate_nav, shaft_nav, stand_to_nav,
)
from benchctl.calib.model import Calibration

SIGMA_FLOOR_F = 1e-9  # m/s^2
SIGMA_FLOOR_W = 1e-10  # rad/s  # a spin shorter than this cannot resolve its rate against the DC term


# ----------------------------------------------------------------------------------------------- features
@dataclass
class SpinFeatures:
    """Least-squares amplitudes of one spin at its rate: y ~ A + R cos(w t) + I sin(w t) per channel."""

    index: int  # segment index in the recording
    mounting: int
    direction: int  # sign of the commanded rate: +1 right-handed about s1
    rate: float  # rad/s, |table rate| estimated from the accelerometers
    n: int
    A: np.ndarray
    R: np.ndarray
    I: np.ndarray
    W: np.ndarray
    Rw: np.ndarray
    Iw: np.ndarray
    res_var_f: np.ndarray  # residual variance per accelerometer channel, (m/s^2)^2
    res_var_w: np.ndarray
    span_s: tuple = (0.0, 0.0)  # first and last sample time (s): the drift model's segment means


@dataclass
class StopFeatures:
    index: int
    mounting: int
    n: int
    f: np.ndarray  # mean raw specific force, m/s^2
    w: np.ndarray  # mean raw rate, rad/s
    res_var_f: np.ndarray
    res_var_w: np.ndarray
    span_s: tuple = (0.0, 0.0)


@dataclass
class Features:
    spins: list[SpinFeatures] = field(default_factory=list)
    stops: list[StopFeatures] = field(default_factory=list)
    # the G-free polish of these features by (lever arm, refine): auto's start and the fft comparison of a run
    # (g_sensitivity False and "auto") share it when they share the features (benchctl.solve.SharedWork)
    polished: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def mountings(self) -> list[int]:
        return sorted({s.mounting for s in self.spins})

    def noise(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-channel white-noise std (m/s^2, rad/s) pooled over all segments' fit residuals."""
        segs = self.spins + self.stops
        dof_f = sum(s.n - (3 if isinstance(s, SpinFeatures) else 1) for s in segs)
        var_f = sum(s.res_var_f * (s.n - (3 if isinstance(s, SpinFeatures) else 1)) for s in segs) / dof_f
        var_w = sum(s.res_var_w * (s.n - (3 if isinstance(s, SpinFeatures) else 1)) for s in segs) / dof_f
        # floors keep noise-free (simulated) data solvable without affecting any real sensor's weights
        return np.sqrt(var_f) + SIGMA_FLOOR_F, np.sqrt(var_w) + SIGMA_FLOOR_W


def spin_rate(t: np.ndarray, accel: np.ndarray, rate_hint: float | None = None) -> float:
    """|table rate| (rad/s) of one spin from the accelerometers (algorithms.md 2.2 step 2).

    Hann window and zero padding to >= 8N, summed power of the three axes, parabola through the log-power
    of the peak, then the Gauss-Newton polish of the least-squares fit on [1, cos wt, sin wt] on the actual
    sample times (the ML single-tone estimator). Samples missing from the IMU stream are bridged by linear
    interpolation for the coarse spectrum only.
    """
    dt = float(np.median(np.diff(t)))
    grid = np.arange(t[0], t[-1] + 0.5 * dt, dt)
    if len(grid) != len(t) or not np.allclose(grid, t, rtol=0, atol=0.01 * dt):
        accel_grid = np.column_stack([np.interp(grid, t, accel[:, i]) for i in range(3)])
    else:
        accel_grid = accel
    n = len(grid)
    x = (accel_grid - accel_grid.mean(axis=0)) * np.hanning(n)[:, None]
    nfft = scipy.fft.next_fast_len(8 * n)
    power = (np.abs(scipy.fft.rfft(x, nfft, axis=0)) ** 2).sum(axis=1)
    omega = 2 * np.pi * scipy.fft.rfftfreq(nfft, dt)
    band = omega > np.pi * MIN_REVOLUTIONS / (t[-1] - t[0])
    if rate_hint:
        band &= (omega > 0.5 * abs(rate_hint)) & (omega < 1.5 * abs(rate_hint))
    k = np.flatnonzero(band)[np.argmax(power[band])]
    lp = np.log(power[k - 1:k + 2])
    shift = 0.5 * (lp[0] - lp[2]) / (lp[0] - 2 * lp[1] + lp[2])
    bin_w = omega[1] - omega[0]
    w0 = omega[k] + shift * bin_w
    return _polish_rate(t - t.mean(), accel, w0, max_step=bin_w)


def _polish_rate(tc: np.ndarray, y: np.ndarray, w: float, max_step: float, iterations: int = 6) -> float:
    """Gauss-Newton on y ~ A + R cos(wt) + I sin(wt) with w shared by the channels: the ML single-tone fit.

    Residual-based steps stay accurate to the noise level, where maximising the captured energy would stall
    at the float resolution of a flat maximum.
    """
    for _ in range(iterations):
        c, s = np.cos(w * tc), np.sin(w * tc)
        G = np.column_stack([np.ones_like(tc), c, s])
        coef, *_ = np.linalg.lstsq(G, y, rcond=None)
        r = (y - G @ coef).T.ravel()  # channels stacked
        d = (tc[:, None] * (-coef[1] * s[:, None] + coef[2] * c[:, None])).T.ravel()
        # eliminate the linear amplitudes from d (variable projection), then one scalar step
        dm = d.reshape(y.shape[1], -1).T
        dm = dm - G @ np.linalg.lstsq(G, dm, rcond=None)[0]
        dm = dm.T.ravel()
        step = float(dm @ r / (dm @ dm))
        w += float(np.clip(step, -max_step, max_step))
        if abs(step) < 1e-15 * max(abs(w), 1.0):
            break
    return float(w)


def _harmonic_fit(tc: np.ndarray, y: np.ndarray, w: float):
    c, s = np.cos(w * tc), np.sin(w * tc)
    G = np.column_stack([np.ones_like(tc), c, s])
    coef, *_ = np.linalg.lstsq(G, y, rcond=None)
    res = y - G @ coef
    return coef, res.var(axis=0) * len(tc) / (len(tc) - 3)


def extract_features(recording) -> Features:
    """Spin and stop features of every steady segment of a recording or experiment (steps 1-3)."""
    exp = as_experiment(recording)
    exp.require_turntable("spectral (fft)")
    feats = Features()
    for i, seg in enumerate(exp.segments):
        t, f, w = exp.samples(seg)
        where = f"segment {i + 1} (mounting {seg.mounting}, {seg.kind} {seg.start:g}-{seg.end:g} s)"
        if len(t) < 10:
            raise NotObservable(f"{where}: only {len(t)} samples; a segment needs at least 10")
        if seg.kind == "stop":
            feats.stops.append(StopFeatures(i, seg.mounting, len(t), f.mean(0), w.mean(0),
                                            f.var(0, ddof=1), w.var(0, ddof=1), (float(t[0]), float(t[-1]))))
            continue
        span = t[-1] - t[0]
        if seg.rate is not None and abs(seg.rate) * span < 2 * np.pi * MIN_REVOLUTIONS:
            raise NotObservable(
                f"{where}: {abs(seg.rate) * span / (2 * np.pi):.2f} revolutions; the spin rate and the "
                f"first harmonic need at least {MIN_REVOLUTIONS:g} (spin longer or faster)")
        rate = spin_rate(t, f, seg.rate)
        tc = t - t.mean()
        cf, vf = _harmonic_fit(tc, f, rate)
        cw, vw = _harmonic_fit(tc, w, rate)
        direction = 1 if (seg.rate is None or seg.rate >= 0) else -1
        feats.spins.append(SpinFeatures(i, seg.mounting, direction, rate, len(t), cf[0], cf[1], cf[2],
                                        cw[0], cw[1], cw[2], vf, vw, (float(t[0]), float(t[-1]))))
    _check_steady(feats, exp)
    return feats


STEADY_FACTOR = 10.0  # a stop whose residual exceeds this multiple of the other stops' noise is not at rest


def _check_steady(feats: Features, exp) -> None:
    """Refuse stops whose data are not at rest (residual far above the noise of the other stops): a remount, a
    bump or a wrong boundary inside a stop would bias every parameter."""
    # Only stops are judged: a spin's residual legitimately holds the table's rate non-uniformity (a 0.01 rad
    # angle wobble leaves ~0.1 m/s^2), which the ML solver models and the runner's steadiness check bounds.
    segs = feats.stops
    if len(segs) < 3:
        return
    res_f = np.array([np.sqrt(np.max(s.res_var_f)) for s in segs])
    res_w = np.array([np.sqrt(np.max(s.res_var_w)) for s in segs])
    noise_f, noise_w = np.median(res_f), np.median(res_w)
    bad = []
    for s, rf, rw in zip(segs, res_f, res_w):
        if rf > STEADY_FACTOR * noise_f + SIGMA_FLOOR_F or rw > STEADY_FACTOR * noise_w + SIGMA_FLOOR_W:
            seg = exp.segments[s.index]
            bad.append(f"segment {s.index + 1} (mounting {seg.mounting}, {seg.kind} {seg.start:g}-{seg.end:g} s): "
                       f"residual {rf:.3g} m/s^2, {rw:.3g} rad/s against {noise_f:.3g} m/s^2, {noise_w:.3g} rad/s "
                       "in the other stops")
    if bad:
        raise NotObservable("stops that are not at rest (the IMU moved during the stop; check the segment "
                            "boundaries): " + "; ".join(bad))


# ----------------------------------------------------------------------------------------------- closed form
def _sym_design(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Row vector c with x^T Q y = c . [Q11, Q22, Q33, Q12, Q13, Q23] (algorithms.md 2.2 step 4)."""
    return np.array([x[0] * y[0], x[1] * y[1], x[2] * y[2],
                     x[0] * y[1] + x[1] * y[0], x[0] * y[2] + x[2] * y[0], x[1] * y[2] + x[2] * y[1]])


def _sym_from6(q: np.ndarray) -> np.ndarray:
    return np.array([[q[0], q[3], q[4]], [q[3], q[1], q[5]], [q[4], q[5], q[2]]])


def fit_ellipsoid(spins: list[SpinFeatures], g_perp: float) -> np.ndarray:
    """Q = S_f^T S_f from R_k^T Q R_k = I_k^T Q I_k = g_perp^2, R_k^T Q I_k = 0 (step 4)."""
    rows, rhs = [], []
    for s in spins:
        rows += [_sym_design(s.R, s.R), _sym_design(s.I, s.I), _sym_design(s.R, s.I)]
        rhs += [g_perp**2, g_perp**2, 0.0]
    M = np.array(rows)
    if np.linalg.matrix_rank(M, tol=1e-6 * np.abs(M).max()) < 6:
        axes = len({s.mounting for s in spins})
        raise NotObservable(
            "accelerometer scale factors and misalignments are not determined: the spins turn about "
            f"{axes} independent axis(es) and the ellipsoid fit needs at least three (mount the IMU with "
            "three different axes along the shaft)")
    q, *_ = np.linalg.lstsq(M, np.array(rhs), rcond=None)
    Q = _sym_from6(q)
    if np.any(np.linalg.eigvalsh(Q) <= 0):
        raise NotObservable("the ellipsoid fit gave a matrix that is not positive definite: the spins do not "
                            "determine the accelerometer scale (check that the IMU was spinning)")
    return Q


def _sqrtm_sym(Q: np.ndarray) -> np.ndarray:
    lam, V = np.linalg.eigh(Q)
    return (V * np.sqrt(lam)) @ V.T


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.sqrt(v @ v)  # np.linalg.norm's own sum for a vector, without its checks (the polish's hot path)


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors, the same products and differences as ``np.cross`` (the same bits) at a tenth of
    its cost: the polish forms ~2 000 of them per solve."""
    a1, a2, a3 = a.tolist()
    b1, b2, b3 = b.tolist()
    return np.array([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1])


def shaft_axes(S_f: np.ndarray, spins: list[SpinFeatures]) -> dict[int, np.ndarray]:
    """Unit shaft direction a_p in the calibrated frame per mounting (F5), averaged over its spins."""
    acc: dict[int, np.ndarray] = {}
    for s in spins:
        e = s.direction * _unit(np.cross(S_f @ s.I, S_f @ s.R))
        acc[s.mounting] = acc.get(s.mounting, 0) + e * s.n
    return {m: _unit(v) for m, v in acc.items()}


def fit_accel_dc(S_f, spins, stops, axes, g, lever_arm: bool):
    """Bias b_f, g sin(beta) and lever arm r from the spins' DC (F2) and the stops (step 6).

    Spin k: S_f A_k + b_f = g sin(beta) a_p - w_k^2 (I - a_p a_p^T) r.
    Stop s: a_p . (S_f y_s + b_f) = g sin(beta) along the shaft, and |P_perp (S_f y_s + b_f)| = g cos(beta)
    across it, linearised about b_f = 0 (iterated by the caller with the tilt).
    """
    rows, rhs, weights = [], [], []
    n_unknown = 7 if lever_arm else 4
    for s in spins:
        a = axes[s.mounting]
        block = np.zeros((3, n_unknown))
        block[:, 0:3] = np.eye(3)
        block[:, 3] = -a
        if lever_arm:
            block[:, 4:7] = s.rate**2 * (np.eye(3) - np.outer(a, a))
        rows.append(block)
        rhs.append(-(S_f @ s.A))
        weights += [s.n] * 3
    sbeta_guess = np.median([axes[s.mounting] @ (S_f @ s.f) for s in stops]) / g if stops else 0.0
    for s in stops:
        a = axes[s.mounting]
        y = S_f @ s.f
        p = y - a * (a @ y)
        u = _unit(p)
        g_perp = g * np.sqrt(max(1 - sbeta_guess**2, 0.0))
        block = np.zeros((2, n_unknown))
        block[0, 0:3], block[0, 3] = a, -1.0
        block[1, 0:3] = u
        rows.append(block)
        rhs.append(np.array([-(a @ y), g_perp - np.linalg.norm(p)]))
        weights += [s.n] * 2
    M, b, wts = np.vstack(rows), np.concatenate(rhs), np.sqrt(np.array(weights, float))
    Mw = M * wts[:, None]
    if np.linalg.matrix_rank(Mw, tol=1e-8 * np.abs(Mw).max()) < n_unknown:
        what = "accelerometer bias, shaft tilt" + (" and lever arm" if lever_arm else "")
        raise NotObservable(
            f"{what} are not separated: with one spin rate and no stops the DC terms mix them (add static "
            "stops, or mountings with each axis both ways along the shaft" +
            (", or solve without the lever arm)" if lever_arm else ")"))
    x, *_ = np.linalg.lstsq(Mw, b * wts, rcond=None)
    return x[0:3], x[3], (x[4:7] if lever_arm else np.zeros(3))


def fit_gyro(spins, stops, axes, earth_along: float, earth_body_stops: list[np.ndarray]):
    """S_w, b_w row by row: [W_k^T, 1][s_w,i; b_w,i] = (w_k + u_a) e_k,i (F3) and the stops (step 7)."""
    rows, rhs, wts = [], [], []
    for s in spins:
        rows.append(np.append(s.W, 1.0))
        rhs.append((s.direction * s.rate + earth_along) * axes[s.mounting])
        wts.append(np.sqrt(s.n))
    for s, u in zip(stops, earth_body_stops):
        rows.append(np.append(s.w, 1.0)), rhs.append(u), wts.append(np.sqrt(s.n))
    M, B, w = np.array(rows), np.array(rhs), np.array(wts)
    Mw = M * w[:, None]
    if len(rows) < 4 or np.linalg.matrix_rank(Mw, tol=1e-9 * np.abs(Mw).max()) < 4:
        raise NotObservable(
            "gyro scale factors, misalignments and biases are not determined: they need spins about three "
            "independent axes plus static stops (or spins in both directions); this recording has "
            f"{len(spins)} spin(s) about {len({s.mounting for s in spins})} axis(es) and {len(stops)} stop(s)")
    X, *_ = np.linalg.lstsq(Mw, B * w[:, None], rcond=None)
    return X[0:3].T, X[3]


# ----------------------------------------------------------------------------------------------- geometry
def _perp_basis(a: np.ndarray, ref: np.ndarray | None = None):
    """Two unit vectors completing a to a right-handed frame (a, m2, m3); m2 is the part of ``ref`` across a
    (pass a fixed ``ref`` so that the frame moves continuously with a)."""
    if ref is None:
        ref = np.eye(3)[np.argmin(np.abs(a))]
    m2 = _unit(ref - a * (a @ ref))
    return m2, _cross3(a, m2)


def _body_up_and_earth(S_f, b_f, stop, a, C_ns, omega_n):
    """Earth rate in the body at a stop: attitude from the measured up direction and the shaft axis."""
    up = _unit(S_f @ stop.f + b_f)
    # Orthonormal triads built from (shaft, up) in both frames give C_zn.
    def triad(x, y):
        t1 = _unit(x)
        t2 = _unit(y - t1 * (t1 @ y))
        return np.column_stack([t1, t2, np.cross(t1, t2)])
    C_zn = triad(a, up) @ triad(C_ns[:, 0], np.array([0.0, 0.0, 1.0])).T
    return C_zn @ omega_n


# ----------------------------------------------------------------------------------------------- drift
DRIFT_HARMONIC_LIMIT = 0.1  # largest random-walk PSD at the spin rate, as a fraction of the white noise PSD


def drift_dc_covariance(spans: list[tuple], n: np.ndarray) -> np.ndarray:
    """Covariance (s) of the segment means of a unit Wiener process about the run's mean over the segments'
    samples: d_s = m_s - sum_r (n_r / N) m_r, with Cov(m_s, m_r) = the mid-time of the earlier segment (after
    the run's start) for disjoint segments and t0 + L / 3 for a segment with itself (noise.py's block formula).
    The reported bias is the run's mean bias (DESIGN.md section 8), so the DC features deviate from the model by
    d_s times the walk's intensity, correlated across segments."""
    t0 = np.array([a for a, _ in spans], float)
    t1 = np.array([b for _, b in spans], float)
    origin = float(t0.min())
    mid = 0.5 * (t0 + t1) - origin
    earlier = np.where(mid[:, None] <= mid[None, :], mid[:, None], mid[None, :])
    C = earlier.copy()
    np.fill_diagonal(C, t0 - origin + (t1 - t0) / 3.0)
    w = np.asarray(n, float) / float(np.sum(n))
    Pm = np.eye(len(w)) - np.outer(np.ones(len(w)), w)
    return Pm @ C @ Pm.T


def check_drift_representable(feats: "Features", drift, sigma_f, sigma_w, fs: float) -> None:
    """Refuse a random walk whose power at the spin rate is more than DRIFT_HARMONIC_LIMIT of the white noise's:
    the features model the walk through the segments' means only; inside a spin it also leaks into the first
    harmonics (PSD q^2 / w^2 against sigma^2 / f_s), whose sigma would then be understated."""
    if drift is None or not feats.spins:
        return
    w_min = min(s.rate for s in feats.spins)
    for name, q, sig in (("accelerometer", drift[0], sigma_f), ("gyroscope", drift[1], sigma_w)):
        ratio = (q / w_min) ** 2 / (float(np.min(sig)) ** 2 / fs)
        if ratio > DRIFT_HARMONIC_LIMIT:
            raise NotObservable(
                f"the {name} bias random walk ({q:.3g} per sqrt(s)) is too strong for the spectral features: at "
                f"the spin rate {w_min:.3g} rad/s its power is {ratio:.2g} of the white noise's (limit "
                f"{DRIFT_HARMONIC_LIMIT:g}); use --method mle")


# ----------------------------------------------------------------------------------------------- polish
class _FeatureModel:
    """Feature-level ML (algorithms.md 5.1): unknowns are S_f (6, symmetric gauge), b_f, g sin(beta), [r],
    S_w (9), b_w, [G (9)], each mounting's shaft axis (2 tangent angles), each spin's phase, each stop's angle.

    With the g-sensitivity G (w = S_w w' + b_w + G f): the spins' gyro DC carries G f_dc, the stops' gyro
    means G f_stop, and the gyros' first harmonic (F4) is S_w^-1 (Omega_perp harmonic - G g_perp (u, v)), with
    the Earth rate across the shaft (components a, b along s2, s3) turning like gravity: R_Omega = a u - s b v,
    I_Omega = s b u + a v (s: the spin's direction).

    drift (q_f, q_w): the biases' random-walk intensities; the DC features (spins' A and W, stops' f and w) of
    each channel are then whitened with their joint covariance sigma^2 / n_s I + q^2 C_d
    (:func:`drift_dc_covariance`), a generalised least squares whose bias is the run's mean."""

    def __init__(self, feats: Features, g, sigma_f, sigma_w, axes0, lever_arm, C_ns_fn, omega_n, g_sens=False,
                 drift=None):
        self.f, self.g, self.lever, self.g_sens = feats, g, lever_arm, g_sens
        self.whiten = None
        if drift is not None:
            segs = feats.spins + feats.stops
            n = np.array([s.n for s in segs], float)
            Cd = drift_dc_covariance([s.span_s for s in segs], n)
            root_n = np.sqrt(n)
            self.whiten = []
            for q, sig in ((drift[0], sigma_f), (drift[1], sigma_w)):
                for c in range(3):  # covariance of the scaled DC residuals sqrt(n_s) / sigma_c (feature - model)
                    cov = np.eye(len(n)) + (q / sig[c]) ** 2 * np.outer(root_n, root_n) * Cd
                    self.whiten.append(np.linalg.inv(np.linalg.cholesky(cov)))
        self.sf, self.sw = sigma_f, sigma_w
        self.mountings = sorted(axes0)
        self.axes0 = axes0
        self.tangent = {m: _perp_basis(axes0[m]) for m in self.mountings}
        self.ref = {m: self.tangent[m][0] for m in self.mountings}
        self.C_ns_fn, self.omega_n = C_ns_fn, omega_n
        self.n_global = 6 + 3 + 1 + (3 if lever_arm else 0) + 9 + 3 + (9 if g_sens else 0)
        self.n = self.n_global + 2 * len(self.mountings) + len(feats.spins) + len(feats.stops)

    def unpack(self, x):
        i = 0
        q = x[i:i + 6]; i += 6
        b_f = x[i:i + 3]; i += 3
        gsb = x[i]; i += 1
        r = x[i:i + 3] if self.lever else np.zeros(3)
        i += 3 if self.lever else 0
        S_w = x[i:i + 9].reshape(3, 3); i += 9
        b_w = x[i:i + 3]; i += 3
        G = np.zeros((3, 3))
        if self.g_sens:
            G = x[i:i + 9].reshape(3, 3); i += 9
        self.G = G
        axes = {}
        for m in self.mountings:
            t1, t2 = self.tangent[m]
            axes[m] = _unit(self.axes0[m] + x[i] * t1 + x[i + 1] * t2); i += 2
        phases = x[i:i + len(self.f.spins)]; i += len(self.f.spins)
        angles = x[i:i + len(self.f.stops)]
        return _sym_from6(q), b_f, gsb, r, S_w, b_w, axes, phases, angles

    def residuals(self, x):
        S_f, b_f, gsb, r, S_w, b_w, axes, phases, angles = self.unpack(x)
        g_perp = np.sqrt(max(self.g**2 - gsb**2, 1e-12))
        Sf_inv, Sw_inv = np.linalg.inv(S_f), np.linalg.inv(S_w)
        G = self.G
        if getattr(self, "_C_ns_at", None) != gsb:  # the finite differences move gsb in one column of 40
            self._C_ns, self._C_ns_at = self.C_ns_fn(gsb / self.g), gsb
        C_ns = self._C_ns
        u_along = C_ns[:, 0] @ self.omega_n
        u_a, u_b = C_ns[:, 1] @ self.omega_n, C_ns[:, 2] @ self.omega_n
        out = []
        dc = []  # scaled DC residuals (6 channels) per segment, spins then stops (whitened together at the end)
        for s, ph in zip(self.f.spins, phases):
            a = axes[s.mounting]
            m2, m3 = _perp_basis(a, self.ref[s.mounting])
            u = np.cos(ph) * m2 - np.sin(ph) * m3
            v = s.direction * (-np.sin(ph) * m2 - np.cos(ph) * m3)
            r_perp = r - a * (a @ r)
            k_h = np.sqrt(s.n / 2.0) / self.sf
            k_0 = np.sqrt(s.n) / self.sf
            f_dc = gsb * a - s.rate**2 * r_perp
            out += [(s.R - Sf_inv @ (g_perp * u)) * k_h, (s.I - Sf_inv @ (g_perp * v)) * k_h]
            dc.append(np.concatenate([(s.A - Sf_inv @ (f_dc - b_f)) * k_0, (s.W - Sw_inv @ (
                (s.direction * s.rate + u_along) * a - b_w - G @ f_dc)) * np.sqrt(s.n) / self.sw]))
            if self.g_sens:
                k_hw = np.sqrt(s.n / 2.0) / self.sw
                R_om = u_a * u - s.direction * u_b * v
                I_om = s.direction * u_b * u + u_a * v
                out += [(s.Rw - Sw_inv @ (R_om - G @ (g_perp * u))) * k_hw,
                        (s.Iw - Sw_inv @ (I_om - G @ (g_perp * v))) * k_hw]
        for s, th in zip(self.f.stops, angles):
            a = axes[s.mounting]
            m2, m3 = _perp_basis(a, self.ref[s.mounting])
            f_z = gsb * a + g_perp * (np.cos(th) * m2 - np.sin(th) * m3)
            C_zs = np.column_stack([a, m2, m3]) @ _rot_x(th).T
            w_z = C_zs @ C_ns.T @ self.omega_n
            dc.append(np.concatenate([(s.f - Sf_inv @ (f_z - b_f)) * np.sqrt(s.n) / self.sf,
                                      (s.w - Sw_inv @ (w_z - b_w - G @ f_z)) * np.sqrt(s.n) / self.sw]))
        dc = np.array(dc)
        if self.whiten is not None:
            dc = np.column_stack([W @ dc[:, c] for c, W in enumerate(self.whiten)])
        return np.concatenate(out + [dc.ravel()])


def _rot_x(th):
    c, s = np.cos(th), np.sin(th)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _initial_phases(model: _FeatureModel, S_f, gsb, axes):
    g_perp = np.sqrt(model.g**2 - gsb**2)
    phases, angles = [], []
    for s in model.f.spins:
        m2, m3 = _perp_basis(axes[s.mounting], model.ref[s.mounting])
        u = S_f @ s.R / g_perp  # = cos(ph) m2 - sin(ph) m3
        phases.append(np.arctan2(-(u @ m3), u @ m2))
    for s in model.f.stops:
        m2, m3 = _perp_basis(axes[s.mounting], model.ref[s.mounting])
        y = S_f @ s.f
        angles.append(np.arctan2(-(y @ m3), y @ m2))
    return np.array(phases), np.array(angles)


# ----------------------------------------------------------------------------------------------- entry point
G_TEST_ALPHA = 1e-3


def _polish(model: _FeatureModel, x0: np.ndarray, refine: bool):
    """(x, J, residuals, converged) of the feature-level weighted least squares from x0 (refine False: x0)."""
    if not refine:
        return x0, _numeric_jacobian(model.residuals, x0), model.residuals(x0), None
    # Started from the closed form, this converges in a few iterations; the cap bounds a bad recording.
    sol = least_squares(model.residuals, x0, method="lm", x_scale="jac", xtol=1e-14, ftol=1e-14, gtol=1e-14,
                        max_nfev=100 * (model.n + 1))
    return sol.x, sol.jac, sol.fun, bool(sol.status > 0)


def solve_fft(recording, gauge: str = "symmetric", lever_arm: bool | str = "auto", refine: bool = True,
              features: Features | None = None, g_sensitivity: bool | str = False,
              drift: tuple[float, float] | None = None) -> Calibration:
    """Calibrate a recording with the spectral method; returns a Calibration with 1-sigma uncertainties.

    lever_arm: True, False or "auto" (estimate it when the plan separates it from the bias and the tilt).
    refine: follow the closed form with the feature-level weighted least squares (default).
    g_sensitivity: True, False or "auto": the gyros' G from the gyro first harmonics of the spins and the
    stops' angles (:class:`_FeatureModel`), started at G = 0; "auto" keeps it when the feature chi-square drops
    by more than the chi^2(9) critical value at G_TEST_ALPHA (a likelihood-ratio test on the features).
    drift: (q_f, q_w) bias random-walk intensities (m/s^2/sqrt(s), rad/s/sqrt(s); benchctl.calib.noise) or None:
    the DC features are then fitted by generalised least squares with the walk's covariance across the segments
    (:class:`_FeatureModel`) and the reported bias is the run's mean; a walk too strong for the features
    (:func:`check_drift_representable`) is refused with NotObservable, pointing to ML.
    """
    exp = as_experiment(recording)
    site = exp.site
    g = float(site.gravity)
    feats = features or extract_features(exp)
    spins, stops = feats.spins, feats.stops
    if not spins:
        raise NotObservable("no spin segments: the spectral method needs spins about three independent axes")
    unknown = [s.mounting for s in stops if s.mounting not in {p.mounting for p in spins}]
    if unknown:
        raise NotObservable(f"stops in mounting(s) {sorted(set(unknown))} have no spin in the same mounting: "
                            "their shaft direction is unknown")
    omega_n = earth_rate_nav(site)
    azimuth = site.shaft_azimuth_deg or 0.0

    # closed form, iterated on the tilt (steps 4-6)
    if lever_arm == "auto":
        try:
            Q = fit_ellipsoid(spins, g)
            S_f = _sqrtm_sym(Q)
            fit_accel_dc(S_f, spins, stops, shaft_axes(S_f, spins), g, True)
            lever = True
        except NotObservable:
            lever = False
    else:
        lever = bool(lever_arm)
    gsb = 0.0
    for _ in range(4):
        if not abs(gsb) < g:  # diverged (seen on spin-only plans with one spin direction per mounting)
            raise NotObservable(f"the shaft tilt iteration diverged (g sin(tilt) = {gsb:.3g} m/s^2)")
        g_perp = np.sqrt(g**2 - gsb**2)
        S_f = _sqrtm_sym(fit_ellipsoid(spins, g_perp))
        axes = shaft_axes(S_f, spins)
        b_f, gsb, r = fit_accel_dc(S_f, spins, stops, axes, g, lever)
    C_ns = stand_to_nav(azimuth, gsb / g)
    earth_stops = [_body_up_and_earth(S_f, b_f, s, axes[s.mounting], C_ns, omega_n) for s in stops]
    S_w, b_w = fit_gyro(spins, stops, axes, C_ns[:, 0] @ omega_n, earth_stops)

    sigma_f, sigma_w = feats.noise()
    if drift is not None:
        drift = (float(drift[0]), float(drift[1]))
        fs = float(getattr(exp, "sample_rate_hz", 0.0) or 1.0 / np.median(np.diff(exp.t)))
        check_drift_representable(feats, drift, sigma_f, sigma_w, fs)
    C_ns_fn = lambda sb: stand_to_nav(azimuth, sb)  # noqa: E731
    model = _FeatureModel(feats, g, sigma_f, sigma_w, axes, lever, C_ns_fn, omega_n, drift=drift)
    phases, angles = _initial_phases(model, S_f, gsb, axes)
    x0 = np.concatenate([[S_f[0, 0], S_f[1, 1], S_f[2, 2], S_f[0, 1], S_f[0, 2], S_f[1, 2]], b_f, [gsb],
                         r if lever else [], S_w.ravel(), b_w, np.zeros(2 * len(model.mountings)), phases, angles])
    key = (lever, refine)
    if key not in feats.polished:
        feats.polished[key] = _polish(model, x0, refine)
    x, J, res, converged = (v.copy() if isinstance(v, np.ndarray) else v for v in feats.polished[key])
    off = 10 + (3 if lever else 0)
    g_test = None
    if g_sensitivity is not False:
        from scipy.special import chdtri  # chi2.isf's own kernel, without importing scipy.stats

        model_g = _FeatureModel(feats, g, sigma_f, sigma_w, axes, lever, C_ns_fn, omega_n, g_sens=True, drift=drift)
        with_g = lambda v: np.insert(v, off + 12, np.zeros(9))  # noqa: E731  (G = 0 after b_w)
        xg, Jg, resg, conv_g = _polish(model_g, with_g(x), refine)
        chi_0 = float(np.sum(model_g.residuals(with_g(x)) ** 2))  # the model without G on the same features
        lr = chi_0 - float(resg @ resg)
        crit = float(chdtri(9, G_TEST_ALPHA))
        keep = g_sensitivity is True or lr > crit
        g_test = {"test": f"feature chi-square drop against chi2(9) at level {G_TEST_ALPHA:g}", "lr": lr,
                  "critical": crit, "added": bool(keep)}
        if keep:
            model, x, J, res, converged = model_g, xg, Jg, resg, conv_g
    cov_x = _covariance(J, model.n, feats)
    S_f, b_f, gsb, r, S_w, b_w, axes, phases, angles = model.unpack(x)
    G = model.G.copy() if model.g_sens else None

    # covariance of the file's parameter vector (S_f 9, b_f, S_w 9, b_w, [r], [G]) from the solver's unknowns
    n_out = 24 + (3 if lever else 0) + (9 if model.g_sens else 0)
    D = np.zeros((n_out, model.n))
    sym_index = [[0, 3, 4], [3, 1, 5], [4, 5, 2]]
    for i in range(3):
        for j in range(3):
            D[3 * i + j, sym_index[i][j]] = 1.0
    D[9:12, 6:9] = np.eye(3)
    D[12:24, off:off + 12] = np.eye(12)
    if lever:
        D[24:27, 10:13] = np.eye(3)
    if model.g_sens:
        D[n_out - 9:, off + 12:off + 21] = np.eye(9)
    cov = D @ cov_x @ D.T

    chi2 = float(res @ res) / max(res.size - model.n, 1)
    cal = Calibration(
        S_f=S_f, b_f=b_f, S_w=S_w, b_w=b_w, gauge="symmetric", method="fft",
        lever_arm_m=r if lever else None, G=G, covariance=cov,
        residuals={"accel_rms": float(np.sqrt(np.mean(sigma_f**2))),
                   "gyro_rms": float(np.sqrt(np.mean(sigma_w**2)))},
        extra={"tilt_rad": float(np.arcsin(gsb / g)), "spin_rates_rad_s": [s.rate for s in spins],
               "feature_chi2": chi2, "lever_arm_estimated": lever, "converged": converged,
               "residual_std": np.concatenate([sigma_f, sigma_w]).tolist(),
               "earth_rate_modelled": bool(getattr(site, "earth_rate", False)), "g_sensitivity_test": g_test,
               "drift": None if drift is None else {
                   "random_walk": {"accelerometer_m_s2_per_sqrt_s": drift[0], "gyroscope_rad_s_per_sqrt_s": drift[1]},
                   "model": "DC features by generalised least squares with the walk's covariance across the "
                            "segments; the bias is the run's mean"}},
    )
    return cal if gauge == "symmetric" else cal.in_gauge(gauge)


def _numeric_jacobian(fun, x, h=1e-7):
    f0 = fun(x)
    J = np.empty((f0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = h * max(1.0, abs(x[i]))
        J[:, i] = (fun(x + d) - fun(x - d)) / (2 * d[i])
    return J


def _covariance(J: np.ndarray, n: int, feats: Features) -> np.ndarray:
    """Inverse Fisher information of the whitened feature model; refuses a rank-deficient problem."""
    scale = np.linalg.norm(J, axis=0)
    scale[scale == 0] = 1.0
    Js = J / scale
    sv = np.linalg.svd(Js, compute_uv=False)
    if sv[-1] < 1e-10 * sv[0]:
        raise NotObservable("the features do not determine every parameter (Fisher information of rank "
                            f"{int(np.sum(sv > 1e-10 * sv[0]))} < {n}); add mountings, stops or spins")
    return np.linalg.inv(Js.T @ Js) / np.outer(scale, scale)
