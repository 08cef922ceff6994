"""Time-domain model of every raw sample of a turntable run, with its analytic Jacobian (algorithms.md 5.2, 6.1).

One model serves both the maximum-likelihood solver (``mle.py``) and the Cramer-Rao bound (``crlb.py``), so the
bound is the information of exactly the model the solver fits.

Physics (sim/physics.py docstring; DESIGN.md section 3). In mounting p the instrument frame is C_p = [e1 e2 e3]
(the shaft frame written in z); the table angle theta turns the shaft frame about e1, and

    f_z = C_p (g sin(beta), g cos(beta) cos(theta), -g cos(beta) sin(theta)) - theta_dot^2 r_perp
          + theta_ddot (e1 x r)
    w_z = theta_dot e1 + C_p u_e(theta),   u_e = Earth rate in the shaft frame (zero when the site has it off)

Raw outputs are modelled in the inverse form y_f = K_f f_z + c_f, y_w = K_w w_z + c_w (K = S^-1, c = -S^-1 b),
which is linear in the calibration; the gauge is fixed by restricting K_f to the gauge's 6-dimensional subspace
(symmetric, or upper triangular: both are preserved by inversion).

Nuisance parameters:
- a mounting with a spin: C_p, updated multiplicatively C_p <- C_p exp([d x]) with d = (0, d2, d3) in the
  shaft frame. Rotation about e1 is left out: it trades against the segment angles (the per-mounting null
  direction of algorithms.md 6.2).
- a spin: phase phi and rate omega of the nominal angle varphi = phi + omega tau (tau: time from the segment
  midpoint), and the rate non-uniformity as H harmonics of that angle,
  theta = varphi + sum_h (a_h cos(h varphi) + b_h sin(h varphi)) (the simulator's wobble is H = 1).
- a stop: its table angle theta.
- a mounting with stops only: each stop's gravity direction d (unit vector, 2 degrees of freedom); its gyros see
  only the vertical Earth rate along d (the azimuth of such a stop is unknown).
Global: K_f (6), c_f (3), K_w (9), c_w (3), shaft tilt beta (1), and the lever arm r (3) when estimated.

A stop's model is constant over the segment, so its contribution to the normal equations comes from the
segment mean and scatter alone; spins are evaluated sample by sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from benchctl.calib.experiment import (  # noqa: F401  (stand_earth_rate, EARTH_RATE_RAD_S re-exported)
    EARTH_RATE_RAD_S, SiteGeometry, as_experiment, site_of, stand_earth_rate,
)

_SKEW = np.array([
    [[0, 0, 0], [0, 0, -1], [0, 1, 0]],
    [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
    [[0, -1, 0], [1, 0, 0], [0, 0, 0]],
], float)  # [E_i x]

GLOBAL_NAMES = (
    [f"accelerometer gauge parameter {i}" for i in range(6)]
    + [f"accelerometer offset {a}" for a in "xyz"]
    + [f"gyroscope inverse matrix {a}{b}" for a in "xyz" for b in "xyz"]
    + [f"gyroscope offset {a}" for a in "xyz"]
    + ["shaft tilt"]
)


def gauge_basis(gauge: str) -> np.ndarray:
    """9x6 basis B with vec_row(K_f) = B p for the gauge's subspace (symmetric or upper-triangular K_f)."""
    B = np.zeros((9, 6))
    if gauge == "symmetric":
        pairs = [((0, 0),), ((1, 1),), ((2, 2),), ((0, 1), (1, 0)), ((0, 2), (2, 0)), ((1, 2), (2, 1))]
    elif gauge == "upper-triangular":
        pairs = [((0, 0),), ((1, 1),), ((2, 2),), ((0, 1),), ((0, 2),), ((1, 2),)]
    else:
        raise ValueError(f"gauge must be 'symmetric' or 'upper-triangular', got {gauge!r}")
    for k, entries in enumerate(pairs):
        for i, j in entries:
            B[3 * i + j, k] = 1.0
    return B


def gauge_coordinates(K_f: np.ndarray, gauge: str) -> np.ndarray:
    """The 6 gauge coordinates p of a K_f that lies in the gauge's subspace."""
    B = gauge_basis(gauge)
    return np.linalg.lstsq(B, K_f.ravel(), rcond=None)[0]


# ----------------------------------------------------------------------------------------------- data
@dataclass
class Segment:
    """One steady segment as the model sees it. ``tau``: sample times from the segment midpoint (s).
    Data (raw y_f, y_w) is optional: the bound needs only the times. ``temp``: the IMU temperature per sample
    (deg C), when the recording has it; t_start, t_end: the segment's first and last sample times (s)."""

    mounting: int  # 0-based index into the model's mountings
    kind: str  # 'stop' | 'spin'
    tau: np.ndarray
    rate_cmd: float = 0.0  # commanded rate (rad/s), signed
    y_f: np.ndarray | None = None
    y_w: np.ndarray | None = None
    source_index: int = -1  # index of the segment in the recording
    # stops: sufficient statistics of the data (mean, per-channel scatter about the mean)
    mean_f: np.ndarray | None = None
    mean_w: np.ndarray | None = None
    scatter: np.ndarray | None = None
    temp: np.ndarray | None = None
    t_start: float = 0.0
    t_end: float = 0.0
    # stops with a temperature: its mean, sum (T - mean)^2 and sum (T - mean)(y - mean) per channel
    mean_temp: float = 0.0
    s_tt: float = 0.0
    s_ty: np.ndarray | None = None

    def __post_init__(self):
        self.n = int(np.size(self.tau))
        if self.temp is not None:
            self.mean_temp = float(np.mean(self.temp))
        if self.kind == "stop" and self.y_f is not None:
            self.mean_f, self.mean_w = self.y_f.mean(axis=0), self.y_w.mean(axis=0)
            dy = np.hstack([self.y_f - self.mean_f, self.y_w - self.mean_w])
            self.scatter = (dy**2).sum(axis=0)
            if self.temp is not None:
                dT = self.temp - self.mean_temp
                self.s_tt, self.s_ty = float(dT @ dT), dT @ dy


Site = SiteGeometry  # what the model needs of the site: gravity (m/s^2) and the Earth rate in the stand frame


@dataclass
class State:
    """Current values of every parameter (see the module docstring)."""

    K_f: np.ndarray
    c_f: np.ndarray
    K_w: np.ndarray
    c_w: np.ndarray
    beta: float
    r: np.ndarray
    C: dict  # mounting index -> 3x3 C_p (mountings with a spin)
    d: dict  # segment index -> unit gravity direction (stops of stop-only mountings)
    phi: dict  # spin index -> phase (rad) at the midpoint
    omega: dict  # spin index -> rate (rad/s)
    harm: dict  # spin index -> (H, 2) harmonic coefficients (a_h, b_h), rad
    theta: dict  # stop index (spin mountings) -> angle (rad)
    N: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))  # raw g-sensitivity, -K_w G
    kap_f: np.ndarray = field(default_factory=lambda: np.zeros(3))  # raw temperature coefficients, -K k
    kap_w: np.ndarray = field(default_factory=lambda: np.zeros(3))
    eps: dict = field(default_factory=dict)  # segment index -> raw bias offsets (6) against segment 0 (drift)

    def copy(self) -> "State":
        return State(self.K_f.copy(), self.c_f.copy(), self.K_w.copy(), self.c_w.copy(), float(self.beta),
                     self.r.copy(), {k: v.copy() for k, v in self.C.items()},
                     {k: v.copy() for k, v in self.d.items()}, dict(self.phi), dict(self.omega),
                     {k: v.copy() for k, v in self.harm.items()}, dict(self.theta), self.N.copy(),
                     self.kap_f.copy(), self.kap_w.copy(), {k: v.copy() for k, v in self.eps.items()})


# ----------------------------------------------------------------------------------------------- model
@dataclass
class BatchModel:
    """Parameter layout, model values and Jacobians for a list of segments.

    Columns: the linear calibration block (n_lin: K_f gauge 6, c_f 3, K_w 9, c_w 3, then N 9 with the
    g-sensitivity, then kappa_f 3, kappa_w 3 with temperature), the tilt, the lever arm, each spin mounting's
    frame, each segment's angles, and with the drift model each segment's raw bias offsets against the first
    segment (6, none for segment 0).

    Extensions (issue 16), all linear in the raw model y_f = K_f f + c_f + eps_f,k + kappa_f dT,
    y_w = K_w w + N f + c_w + eps_w,k + kappa_w dT (dT = T - T_ref, T_ref the mean temperature of the samples):
    - g_sensitivity: N = -K_w G, G acting on the calibrated specific force (w = S_w w' + b_w + G f);
    - temperature: kappa = -K k, biases b + k (T - T_ref);
    - drift (q_f, q_w: random-walk intensities of the raw biases, per sqrt(s)): a constant offset per segment
      with the prior of a Wiener process's segment averages (k_jk = midpoint of the earlier segment j - t_0,
      k_jj = start_j - t_0 + T_j / 3) whose common level is left free (diffuse start); the offsets are
      taken against segment 0, so c is segment 0's level and the reported bias the sample mean over the run
      (c + sum_k n_k eps_k / N). The prior enters the normal equations as pseudo-observations
      eps^T Lambda eps (a MAP fit; its information is the Bayesian bound of the same model).
    """

    segments: list[Segment]
    site: Site
    gauge: str = "symmetric"
    lever_arm: bool = False
    harmonics: int = 0
    g_sensitivity: bool = False
    temperature: bool = False
    drift: tuple | None = None  # (q_f, q_w) raw random-walk intensities, per sqrt(s)
    spin_mountings: set = field(init=False, default_factory=set)  # mountings with a spin (frame parameters)

    def __post_init__(self):
        self.B = gauge_basis(self.gauge)
        self.spin_mountings = {s.mounting for s in self.segments if s.kind == "spin"}
        H = self.harmonics
        names = list(GLOBAL_NAMES[:21])
        if self.g_sensitivity:
            names += [f"gyroscope g-sensitivity (raw) {a}{b}" for a in "xyz" for b in "xyz"]
        if self.temperature:
            if any(s.temp is None for s in self.segments):
                raise ValueError("the temperature model needs the IMU temperature of every sample")
            names += [f"{t} temperature coefficient (raw) {a}" for t in ("accelerometer", "gyroscope") for a in "xyz"]
        self.n_lin = len(names)
        names += ["shaft tilt"] + ([f"lever arm {a}" for a in "xyz"] if self.lever_arm else [])
        self.n_global = len(names)
        self.mount_cols = {}
        for p in sorted(self.spin_mountings):
            self.mount_cols[p] = np.arange(len(names), len(names) + 2)
            names += [f"mounting {p + 1} shaft direction {a}" for a in ("e2", "e3")]
        self.seg_cols = []
        for k, s in enumerate(self.segments):
            if s.kind == "spin":
                extra = [f"spin {k} phase", f"spin {k} rate"] + [
                    f"spin {k} harmonic {h} {c}" for h in range(1, H + 1) for c in ("cos", "sin")]
            elif s.mounting in self.spin_mountings:
                extra = [f"stop {k} angle"]
            else:
                extra = [f"stop {k} gravity direction {i}" for i in (1, 2)]
            self.seg_cols.append(np.arange(len(names), len(names) + len(extra)))
            names += extra
        self.drift_cols = [np.arange(0, dtype=int)]
        if self.drift is not None:
            for k in range(1, len(self.segments)):
                self.drift_cols.append(np.arange(len(names), len(names) + 6))
                names += [f"segment {k} {t} offset {a}" for t in ("accelerometer", "gyroscope") for a in "xyz"]
        else:
            self.drift_cols += [np.arange(0, dtype=int)] * (len(self.segments) - 1)
        self.names = names
        self.n_params = len(names)
        self.beta_col = self.n_lin
        self.r_cols = np.arange(self.n_lin + 1, self.n_lin + 4) if self.lever_arm else np.arange(0)
        self.n_samples = sum(s.n for s in self.segments)
        self.temp_ref = (sum(s.n * s.mean_temp for s in self.segments) / self.n_samples
                         if self.temperature else 0.0)
        self._raw_layout()
        self.prior = self._drift_prior() if self.drift is not None else None

    def _raw_layout(self) -> None:
        """Index tables of the raw linear block (full K_f 9, c_f, K_w 9, c_w, [N 9], [kappa_f, kappa_w]) per
        channel, in the order of that channel's regressors: accelerometer [f, 1, dT], gyro [w, f, 1, dT];
        and T_lin, the map from the model's linear columns (K_f in the gauge's 6) to the raw block."""
        L = 24 + (9 if self.g_sensitivity else 0) + (6 if self.temperature else 0)
        k0 = 24 + (9 if self.g_sensitivity else 0)
        self.idx_f, self.idx_w = [], []
        for i in range(3):
            self.idx_f.append(np.array([3 * i, 3 * i + 1, 3 * i + 2, 9 + i] + ([k0 + i] if self.temperature else [])))
            self.idx_w.append(np.array([12 + 3 * i, 13 + 3 * i, 14 + 3 * i]
                                       + ([24 + 3 * i, 25 + 3 * i, 26 + 3 * i] if self.g_sensitivity else [])
                                       + [21 + i] + ([k0 + 3 + i] if self.temperature else [])))
        T = np.zeros((L, self.n_lin))
        T[0:9, 0:6] = self.B
        T[9:, 6:] = np.eye(L - 9)
        self.n_raw_lin, self.T_lin = L, T

    def _drift_prior(self) -> np.ndarray:
        """Prior precision over the drift columns (module docstring), per unit intensity, before dividing each
        channel by its q^2: (K-1, K-1) for one channel."""
        K = len(self.segments)
        if K < 2:
            return np.zeros((0, 0))
        t0 = min(s.t_start for s in self.segments)
        a = np.array([s.t_start - t0 for s in self.segments])
        T = np.array([max(s.t_end - s.t_start, 1e-9) for s in self.segments])
        mid = a + 0.5 * T
        order = np.argsort(a)
        Kc = np.empty((K, K))
        for j in range(K):
            for l in range(K):
                if j == l:
                    Kc[j, j] = a[j] + T[j] / 3.0
                else:  # the earlier segment's midpoint (segments do not overlap)
                    Kc[j, l] = mid[j] if a[j] < a[l] else mid[l]
        del order
        # precision of the segment averages with a diffuse common level, then with segment 0's level fixed
        Ki = np.linalg.inv(Kc + 1e-12 * np.trace(Kc) * np.eye(K))
        one = np.ones(K)
        Lc = Ki - np.outer(Ki @ one, Ki @ one) / (one @ Ki @ one)
        return 0.5 * (Lc[1:, 1:] + Lc[1:, 1:].T)

    # -- columns ---------------------------------------------------------------------------------------
    def n_nuisance(self, k: int) -> int:
        """Nuisance columns of segment k: tilt, lever arm, its mounting's frame, its own angles."""
        s = self.segments[k]
        return (1 + len(self.r_cols) + (2 if s.mounting in self.mount_cols else 0) + len(self.seg_cols[k]))

    def columns(self, k: int) -> np.ndarray:
        """Parameter columns segment k depends on: globals, its mounting's, its own, its drift offsets."""
        s = self.segments[k]
        parts = [np.arange(self.n_global)]
        if s.mounting in self.mount_cols:
            parts.append(self.mount_cols[s.mounting])
        parts.append(self.seg_cols[k])
        parts.append(self.drift_cols[k])
        return np.concatenate(parts)

    # -- signals and their derivatives ------------------------------------------------------------------
    def signals(self, k: int, st: State, jac: bool = True):
        """True f_z, w_z (N,3) of segment k (N = 1 for a stop) and, with ``jac``, their derivatives with
        respect to the nuisance columns of ``columns(k)`` (N,3,m): tilt, lever arm, mounting and segment angles."""
        s = self.segments[k]
        g, beta = self.site.gravity, st.beta
        cb, sb = np.cos(beta), np.sin(beta)
        u_s = self.site.u_s(beta)
        du_s = (self.site.u_s(beta + 1e-6) - self.site.u_s(beta - 1e-6)) / 2e-6 if self.site.earth_rate else u_s
        nr = 3 if self.lever_arm else 0

        if s.kind == "stop" and s.mounting not in self.spin_mountings:
            d = st.d[k]
            w_up = self.site.vertical_earth_rate()
            f, w = (g * d)[None], (w_up * d)[None]
            if not jac:
                return f, w, None, None
            t1, t2 = _perpendicular_basis(d)
            dd = np.column_stack([np.cross(t1, d), np.cross(t2, d)])  # d d / d eps
            m = 1 + nr + 2
            df, dw = np.zeros((1, 3, m)), np.zeros((1, 3, m))
            df[0, :, 1 + nr:] = g * dd
            dw[0, :, 1 + nr:] = w_up * dd
            return f, w, df, dw

        C = st.C[s.mounting]
        e1 = C[:, 0]
        if s.kind == "stop":
            theta = np.array([st.theta[k]])
            rate = acc = np.zeros(1)
        else:
            phi, om = st.phi[k], st.omega[k]
            vphi = phi + om * s.tau
            H = self.harmonics
            if H:
                hh = np.arange(1, H + 1)
                a, b = st.harm[k][:, 0], st.harm[k][:, 1]
                ch, sh = np.cos(np.outer(vphi, hh)), np.sin(np.outer(vphi, hh))
                theta = vphi + ch @ a + sh @ b
                D1 = 1.0 + ch @ (hh * b) - sh @ (hh * a)
                D2 = -(ch @ (hh**2 * a) + sh @ (hh**2 * b))
                D3 = sh @ (hh**3 * a) - ch @ (hh**3 * b)
            else:
                theta, D1, D2, D3 = vphi, np.ones_like(vphi), np.zeros_like(vphi), np.zeros_like(vphi)
            rate, acc = om * D1, om * om * D2
        c, sn = np.cos(theta), np.sin(theta)
        n = theta.size
        q_f = np.column_stack([np.full(n, g * sb), g * cb * c, -g * cb * sn])
        u_e = np.column_stack([np.full(n, u_s[0]), c * u_s[1] + sn * u_s[2], -sn * u_s[1] + c * u_s[2]])
        f = q_f @ C.T
        w = rate[:, None] * e1 + u_e @ C.T
        r = st.r
        lever = self.lever_arm and s.kind == "spin"
        if lever:
            r_perp = r - e1 * (e1 @ r)
            e1xr = np.cross(e1, r)
            f = f - (rate**2)[:, None] * r_perp + acc[:, None] * e1xr
        if not jac:
            return f, w, None, None

        m = self.n_nuisance(k)
        df, dw = np.zeros((n, 3, m)), np.zeros((n, 3, m))
        # tilt (column 0 of the non-calibration part)
        dq_beta = np.column_stack([np.full(n, g * cb), -g * sb * c, g * sb * sn])
        df[:, :, 0] = dq_beta @ C.T
        if self.site.earth_rate:
            du_e = np.column_stack([np.full(n, du_s[0]), c * du_s[1] + sn * du_s[2],
                                    -sn * du_s[1] + c * du_s[2]])
            dw[:, :, 0] = du_e @ C.T
        j = 1
        # lever arm: df/dr = -rate^2 (I - e1 e1^T) + acc [e1 x]
        if self.lever_arm:
            if lever:
                P = np.eye(3) - np.outer(e1, e1)
                E = np.cross(e1, np.eye(3))  # columns: e1 x E_i  -> [e1 x]
                df[:, :, j:j + 3] = -(rate**2)[:, None, None] * P + acc[:, None, None] * E.T
            j += 3
        # mounting rotation d2, d3 (about e2, e3)
        for axis in (1, 2):
            G = C @ _SKEW[axis]
            de1 = G[:, 0]
            dfm = q_f @ G.T
            dwm = rate[:, None] * de1 + u_e @ G.T
            if lever:
                dfm = dfm + (rate**2)[:, None] * (de1 * (e1 @ r) + e1 * (de1 @ r)) + acc[:, None] * np.cross(de1, r)
            df[:, :, j], dw[:, :, j] = dfm, dwm
            j += 1
        # derivatives with respect to theta, theta_dot, theta_ddot
        f_th = np.column_stack([np.zeros(n), -g * cb * sn, -g * cb * c]) @ C.T
        w_th = np.column_stack([np.zeros(n), -sn * u_s[1] + c * u_s[2], -c * u_s[1] - sn * u_s[2]]) @ C.T
        if s.kind == "stop":
            df[:, :, j], dw[:, :, j] = f_th, w_th
            return f, w, df, dw
        f_rate = -2.0 * rate[:, None] * r_perp if lever else np.zeros((n, 3))
        f_acc = e1xr if lever else np.zeros(3)

        def put(col, d_th, d_rate, d_acc):
            df[:, :, col] = d_th[:, None] * f_th + d_rate[:, None] * f_rate + d_acc[:, None] * f_acc
            dw[:, :, col] = d_th[:, None] * w_th + d_rate[:, None] * e1

        tau = s.tau
        put(j, D1, om * D2, om * om * D3)  # phase
        put(j + 1, tau * D1, D1 + om * tau * D2, 2 * om * D2 + om * om * tau * D3)  # rate
        for h in range(1, self.harmonics + 1):
            chh, shh = np.cos(h * vphi), np.sin(h * vphi)
            col = j + 2 + 2 * (h - 1)
            put(col, chh, -om * h * shh, -om * om * h * h * chh)
            put(col + 1, shh, om * h * chh, -om * om * h * h * shh)
        return f, w, df, dw

    # -- raw-sample model and the whitened normal equations ---------------------------------------------
    def _temp_regressor(self, k: int, mean_only: bool):
        """T - T_ref per sample of segment k (one value for a stop: its mean). With the drift model too, the
        segment's mean temperature only: inside a segment the piecewise-constant drift model leaves the random
        walk unmodelled, and a within-segment slope on temperature would take it for a temperature effect with
        an over-confident sigma; between segments the drift prior accounts for it."""
        s = self.segments[k]
        if not self.temperature:
            return None
        if mean_only:
            return np.array([s.mean_temp - self.temp_ref])
        if self.drift is not None:
            return np.full(s.n, s.mean_temp - self.temp_ref)
        return s.temp - self.temp_ref

    def _offsets(self, k: int, st: State) -> np.ndarray:
        return st.eps.get(k, np.zeros(6)) if self.drift is not None else np.zeros(6)

    def raw_model(self, k: int, st: State):
        """Modelled raw y_f, y_w (N,3) of segment k (N = 1 for a stop: the model at its mean temperature)."""
        f, w, _, _ = self.signals(k, st, jac=False)
        e = self._offsets(k, st)
        y_f = f @ st.K_f.T + st.c_f + e[:3]
        y_w = w @ st.K_w.T + f @ st.N.T + st.c_w + e[3:]
        dT = self._temp_regressor(k, self.segments[k].kind == "stop")
        if dT is not None:
            y_f = y_f + dT[:, None] * st.kap_f
            y_w = y_w + dT[:, None] * st.kap_w
        return y_f, y_w

    def _regressors(self, f, w, dT):
        """Per-triad regressor matrices of the raw linear block (see _raw_layout)."""
        n = f.shape[0]
        X_f = [f, np.ones((n, 1))] + ([dT[:, None]] if dT is not None else [])
        X_w = [w] + ([f] if self.g_sensitivity else []) + [np.ones((n, 1))] + ([dT[:, None]] if dT is not None else [])
        return np.hstack(X_f), np.hstack(X_w)

    def jacobian(self, k: int, st: State):
        """The full Jacobian of the raw model of segment k over ``columns(k)``, (N,6,len(columns(k))) (accel
        rows, then gyro); for tests and checks only: the solver uses the block formulas of ``normal_equations``."""
        f, w, df, dw = self.signals(k, st, jac=True)
        s = self.segments[k]
        n, m = f.shape[0], df.shape[2]
        X_f, X_w = self._regressors(f, w, self._temp_regressor(k, s.kind == "stop"))
        L = self.n_raw_lin
        J = np.zeros((n, 6, L + m))
        for i in range(3):
            J[:, i, self.idx_f[i]] = X_f
            J[:, 3 + i, self.idx_w[i]] = X_w
        J[:, :3, L:] = np.einsum("ij,njm->nim", st.K_f, df)
        J[:, 3:, L:] = np.einsum("ij,njm->nim", st.K_w, dw) + np.einsum("ij,njm->nim", st.N, df)
        Tfull = np.zeros((L + m, self.n_lin + m))
        Tfull[:L, :self.n_lin] = self.T_lin
        Tfull[L:, self.n_lin:] = np.eye(m)
        J = J @ Tfull
        return self._with_offset_columns(J, k, axis=2)

    def _with_offset_columns(self, M, k, axis):
        """M over (linear, nuisance) with segment k's drift columns appended: copies of the c columns."""
        if not len(self.drift_cols[k]):
            return M
        dup = np.array([6, 7, 8, 18, 19, 20])
        return np.concatenate([M, np.take(M, dup, axis=axis)], axis=axis)

    def _segment_blocks(self, k: int, st: State, wt: np.ndarray, data):
        """Normal-equation blocks of one segment over columns(k): J^T W J and J^T W res (W = diag(wt^2) per
        channel), from the structure of the raw model (linear in the calibration block: channel i's Jacobian
        there is its regressor matrix) without forming J."""
        f, w, df, dw = self.signals(k, st, jac=True)
        s = self.segments[k]
        dT = self._temp_regressor(k, s.kind == "stop")
        res = None
        if data is not None:
            e = self._offsets(k, st)
            y_f = f @ st.K_f.T + st.c_f + e[:3]
            y_w = w @ st.K_w.T + f @ st.N.T + st.c_w + e[3:]
            if dT is not None:
                y_f = y_f + dT[:, None] * st.kap_f
                y_w = y_w + dT[:, None] * st.kap_w
            res = np.concatenate([data[0] - y_f, data[1] - y_w], axis=1)
        m = df.shape[2]
        n = f.shape[0]
        Pf = np.matmul(st.K_f, df)  # (N,3,m)
        Pw = np.matmul(st.K_w, dw)
        if self.g_sensitivity:
            Pw = Pw + np.matmul(st.N, df)
        X_f, X_w = self._regressors(f, w, dT)
        L = self.n_raw_lin
        A = np.zeros((L + m, L + m))
        gvec = np.zeros(L + m)
        W2 = wt**2
        nn = slice(L, L + m)
        for X, P, idx, ch0 in ((X_f, Pf, self.idx_f, 0), (X_w, Pw, self.idx_w, 3)):
            w2 = W2[ch0:ch0 + 3]
            p = X.shape[1]
            XtX = X.T @ X
            Pw2 = P * w2[None, :, None]
            XtP = (X.T @ Pw2.reshape(n, 3 * m)).reshape(p, 3, m)  # channel i's block: [:, i, :] (weighted)
            A[nn, nn] += P.reshape(-1, m).T @ Pw2.reshape(-1, m)
            if res is not None:
                rw = res[:, ch0:ch0 + 3] * w2  # (N,3)
                XtR = X.T @ rw
                gvec[nn] += rw.ravel() @ P.reshape(-1, m)
            for i in range(3):
                A[np.ix_(idx[i], idx[i])] += w2[i] * XtX
                A[idx[i], nn] += XtP[:, i, :]
                A[nn, idx[i]] += XtP[:, i, :].T
                if res is not None:
                    gvec[idx[i]] += XtR[:, i]
        Tfull = np.zeros((L + m, self.n_lin + m))
        Tfull[:L, :self.n_lin] = self.T_lin
        Tfull[L:, self.n_lin:] = np.eye(m)
        A = Tfull.T @ A @ Tfull
        gvec = Tfull.T @ gvec
        A = self._with_offset_columns(self._with_offset_columns(A, k, 0), k, 1)
        gvec = self._with_offset_columns(gvec, k, 0)
        return A, gvec, res

    def _temperature_within_stop(self, k, st, W2, A, g, cols):
        """A stop's temperature varies about its mean: the within-stop part of kappa's regression (the rest of
        the model is constant over the stop and orthogonal to it); returns its change of the residual sums."""
        s = self.segments[k]
        if not self.temperature or s.s_tt == 0.0 or self.drift is not None:
            return np.zeros(6)
        kap = np.concatenate([st.kap_f, st.kap_w])
        k0 = 21 + (9 if self.g_sensitivity else 0)
        if A is not None:
            for c in range(6):
                A[k0 + c, k0 + c] += W2[c] * s.s_tt
                g[k0 + c] += W2[c] * (s.s_ty[c] - kap[c] * s.s_tt)
        return -2.0 * kap * s.s_ty + kap**2 * s.s_tt

    def normal_equations(self, st: State, sigma: np.ndarray, jac: bool = True, kinds=("stop", "spin")):
        """Whitened normal equations A = J^T J, g = J^T r (r = (y - h)/sigma), the cost sum r^2 and the
        per-channel residual sums of squares (unweighted). sigma: 6 per-channel noise std (accel, gyro).
        Without data (planning) only A is meaningful; ``kinds`` restricts the sums to stops or spins. With the
        drift model the prior's pseudo-observations are included in A, g and the cost (not in the sums)."""
        A = np.zeros((self.n_params, self.n_params)) if jac else None
        g = np.zeros(self.n_params) if jac else None
        rss = np.zeros(6)
        wt = 1.0 / np.asarray(sigma, float)
        for k, s in enumerate(self.segments):
            if s.kind not in kinds:
                continue
            stop = s.kind == "stop"
            if stop:
                data = None if s.mean_f is None else (s.mean_f[None], s.mean_w[None])
            else:
                data = None if s.y_f is None else (s.y_f, s.y_w)
            if jac:
                As, gs, res = self._segment_blocks(k, st, wt, data)
                cols = self.columns(k)
                # a stop's model is constant: n times one sample's information
                A[np.ix_(cols, cols)] += s.n * As if stop else As
                g[cols] += s.n * gs if stop else gs
            elif data is not None:
                y_f, y_w = self.raw_model(k, st)
                res = np.concatenate([data[0] - y_f, data[1] - y_w], axis=1)
            if data is not None:
                rss += (s.scatter + s.n * res[0] ** 2) if stop else (res**2).sum(axis=0)
            if stop and s.mean_f is not None:
                rss += self._temperature_within_stop(k, st, wt**2, A, g, None)
            elif stop and jac and self.temperature:  # planning: the within-stop temperature information
                self._temperature_within_stop(k, st, wt**2, A, g, None)
        cost = float(np.sum(rss * wt**2))
        if self.prior is not None and self.prior.size:
            cost += self._add_prior(st, A, g)
        return A, g, cost, rss

    def _add_prior(self, st: State, A, g) -> float:
        """The drift prior's pseudo-observations (module docstring); returns their cost."""
        q = np.repeat(np.maximum(np.asarray(self.drift, float), 1e-30), 3)
        E = np.array([st.eps.get(k, np.zeros(6)) for k in range(1, len(self.segments))])  # (K-1, 6)
        cols = np.array([self.drift_cols[k] for k in range(1, len(self.segments))])  # (K-1, 6)
        cost = 0.0
        for c in range(6):
            Lam = self.prior / q[c] ** 2
            cost += float(E[:, c] @ Lam @ E[:, c])
            if A is not None:
                A[np.ix_(cols[:, c], cols[:, c])] += Lam
                g[cols[:, c]] -= Lam @ E[:, c]
        return cost

    # -- parameter updates ---------------------------------------------------------------------------------
    def retract(self, st: State, dx: np.ndarray) -> State:
        """The state moved by a step dx over the parameter columns (rotations multiplicatively)."""
        from scipy.spatial.transform import Rotation  # here: the bound (benchctl check) never steps

        out = st.copy()
        out.K_f = out.K_f + (self.B @ dx[0:6]).reshape(3, 3)
        out.c_f = out.c_f + dx[6:9]
        out.K_w = out.K_w + dx[9:18].reshape(3, 3)
        out.c_w = out.c_w + dx[18:21]
        j = 21
        if self.g_sensitivity:
            out.N = out.N + dx[21:30].reshape(3, 3)
            j = 30
        if self.temperature:
            out.kap_f = out.kap_f + dx[j:j + 3]
            out.kap_w = out.kap_w + dx[j + 3:j + 6]
        out.beta = out.beta + dx[self.beta_col]
        if self.lever_arm:
            out.r = out.r + dx[self.r_cols]
        for p, cols in self.mount_cols.items():
            rv = np.array([0.0, dx[cols[0]], dx[cols[1]]])
            out.C[p] = out.C[p] @ Rotation.from_rotvec(rv).as_matrix()
        for k, s in enumerate(self.segments):
            cols = self.seg_cols[k]
            if s.kind == "spin":
                out.phi[k] += dx[cols[0]]
                out.omega[k] += dx[cols[1]]
                if self.harmonics:
                    out.harm[k] = out.harm[k] + dx[cols[2:]].reshape(-1, 2)
            elif s.mounting in self.spin_mountings:
                out.theta[k] += dx[cols[0]]
            else:
                d = out.d[k]
                t1, t2 = _perpendicular_basis(d)
                rv = dx[cols[0]] * t1 + dx[cols[1]] * t2
                out.d[k] = Rotation.from_rotvec(rv).apply(d)
            if len(self.drift_cols[k]):
                out.eps[k] = out.eps.get(k, np.zeros(6)) + dx[self.drift_cols[k]]
        return out

    def with_options(self, **options) -> "BatchModel":
        """The same segments and site with some options changed (lever_arm, harmonics, g_sensitivity,
        temperature, drift); an option given as None keeps its value."""
        keep = dict(gauge=self.gauge, lever_arm=self.lever_arm, harmonics=self.harmonics,
                    g_sensitivity=self.g_sensitivity, temperature=self.temperature, drift=self.drift)
        keep.update({k: v for k, v in options.items() if v is not None or k == "drift"})
        return BatchModel(self.segments, self.site, **keep)

    def adapt_state(self, st: State) -> State:
        """The state with harmonic arrays sized for this model (new harmonics start at zero) and the
        parameters this model does not have set to zero."""
        out = st.copy()
        H = self.harmonics
        for k, s in enumerate(self.segments):
            if s.kind == "spin":
                old = out.harm.get(k, np.zeros((0, 2)))
                new = np.zeros((H, 2))
                new[:min(H, len(old))] = old[:H]
                out.harm[k] = new
        if not self.lever_arm:
            out.r = np.zeros(3)
        if not self.g_sensitivity:
            out.N = np.zeros((3, 3))
        if not self.temperature:
            out.kap_f, out.kap_w = np.zeros(3), np.zeros(3)
        if self.drift is None:
            out.eps = {}
        return out

    # -- calibration vector -----------------------------------------------------------------------------
    def calibration_of(self, st: State):
        """S_f, b_f, S_w, b_w (and r) from the inverse form, and the Jacobian G of model.py's parameter
        vector (vec_row S_f, b_f, vec_row S_w, b_w[, r][, G][, k_f, k_w]) with respect to the model's columns.
        b is the run's mean bias: with the drift model, -S (c + sum_k n_k eps_k / N)."""
        S_f, S_w = np.linalg.inv(st.K_f), np.linalg.inv(st.K_w)
        wts = np.array([s.n for s in self.segments], float) / self.n_samples
        e_mean = sum((wts[k] * st.eps[k] for k in st.eps), np.zeros(6)) if self.drift is not None else np.zeros(6)
        cbar_f, cbar_w = st.c_f + e_mean[:3], st.c_w + e_mean[3:]
        b_f, b_w = -S_f @ cbar_f, -S_w @ cbar_w
        nout = 24 + (3 if self.lever_arm else 0) + (9 if self.g_sensitivity else 0) + (6 if self.temperature else 0)
        G = np.zeros((nout, self.n_params))
        dS = {}
        # dS = -S dK S (row-major vec: vec(A X B) = (A kron B^T) vec X); db = -dS cbar - S dcbar
        for key, S, c, krow, kcols, ccols, brow, basis, ch in (
            ("f", S_f, cbar_f, 0, np.arange(0, 6), np.arange(6, 9), 9, self.B, slice(0, 3)),
            ("w", S_w, cbar_w, 12, np.arange(9, 18), np.arange(18, 21), 21, np.eye(9), slice(3, 6)),
        ):
            dS[key] = -np.kron(S, S.T) @ basis
            G[krow:krow + 9, kcols] = dS[key]
            G[brow:brow + 3, kcols] = -np.kron(np.eye(3), c) @ dS[key]
            G[brow:brow + 3, ccols] = -S
            for k in range(1, len(self.segments)):
                if len(self.drift_cols[k]):
                    G[brow:brow + 3, self.drift_cols[k][ch]] = -S * wts[k]
        row = 24
        r = None
        if self.lever_arm:
            G[row:row + 3, self.r_cols] = np.eye(3)
            r = st.r.copy()
            row += 3
        extras = {}
        if self.g_sensitivity:  # G = -S_w N: dG = -dS_w N - S_w dN
            extras["G"] = -S_w @ st.N
            G[row:row + 9, 9:18] = -np.kron(np.eye(3), st.N.T) @ dS["w"]
            G[row:row + 9, 21:30] = -np.kron(S_w, np.eye(3))
            row += 9
        if self.temperature:  # k = -S kappa
            k0 = 21 + (9 if self.g_sensitivity else 0)
            extras["k_f"], extras["k_w"] = -S_f @ st.kap_f, -S_w @ st.kap_w
            G[row:row + 3, 0:6] = -np.kron(np.eye(3), st.kap_f) @ dS["f"]
            G[row:row + 3, k0:k0 + 3] = -S_f
            G[row + 3:row + 6, 9:18] = -np.kron(np.eye(3), st.kap_w) @ dS["w"]
            G[row + 3:row + 6, k0 + 3:k0 + 6] = -S_w
        self.extras = extras
        return S_f, b_f, S_w, b_w, r, G

    def bias_path(self, st: State, cov: np.ndarray | None = None) -> dict | None:
        """The drift model's segment biases about the run's mean bias, calibrated units, with their 1-sigma from
        ``cov`` (the inverse information over the model's columns): b_k - b = -S (eps_k - sum_j n_j eps_j / N)."""
        if self.drift is None:
            return None
        S_f, S_w = np.linalg.inv(st.K_f), np.linalg.inv(st.K_w)
        K = len(self.segments)
        wts = np.array([s.n for s in self.segments], float) / self.n_samples
        eps = np.array([st.eps.get(k, np.zeros(6)) for k in range(K)])
        dev = eps - wts @ eps
        out = {"t": [0.5 * (s.t_start + s.t_end) for s in self.segments],
               "accelerometer": (-dev[:, :3] @ S_f.T).tolist(), "gyroscope": (-dev[:, 3:] @ S_w.T).tolist(),
               "random_walk_prior": [float(self.drift[0]), float(self.drift[1])]}
        if cov is not None:
            std = np.zeros((K, 6))
            for k in range(K):
                for c in range(6):
                    a = np.zeros(self.n_params)  # linear map of eps_k,c - mean over the drift columns
                    for j in range(1, K):
                        a[self.drift_cols[j][c]] -= wts[j]
                    if k:
                        a[self.drift_cols[k][c]] += 1.0
                    std[k, c] = np.sqrt(max(a @ cov @ a, 0.0))
            out["accelerometer_std"] = std[:, :3].tolist()
            out["gyroscope_std"] = std[:, 3:].tolist()
        return out


def _perpendicular_basis(d: np.ndarray):
    """Two unit vectors completing d to an orthonormal basis."""
    a = np.eye(3)[np.argmin(np.abs(d))]
    t1 = np.cross(d, a)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(d, t1)


# ----------------------------------------------------------------------------------------------- recordings
def segments_from_recording(recording, with_data: bool = True, usable: np.ndarray | None = None) -> list[Segment]:
    """Model segments from a recording's experiment (``experiment.as_experiment``: a Recording, or anything
    with t, accel, gyro and segments carrying mounting, kind, start, end, rate). Mountings are renumbered 0..
    in order of appearance. ``usable``: per-sample mask of the samples that may enter (False: clipped,
    benchctl.calib.sanity); the IMU temperature (column ``temp``) comes along when the recording has it."""
    from benchctl.calib.noise import recording_temperature

    exp = as_experiment(recording)
    exp.require_turntable("batch (mle, crlb)")
    temp = recording_temperature(recording)
    mounting_index: dict = {}
    out = []
    for i, seg in enumerate(exp.segments):
        kind = seg.kind
        idx = np.arange(len(exp.t))[seg.samples]
        if usable is not None:
            idx = idx[usable[seg.samples]]
        ts, y_f, y_w = exp.t[idx], exp.accel[idx], exp.gyro[idx]
        if ts.size < 3:
            raise ValueError(f"segment {i} ({kind}, mounting {seg.mounting}): fewer than 3 samples")
        p = mounting_index.setdefault(seg.mounting, len(mounting_index))
        rate = seg.rate
        if kind == "spin" and (rate is None or float(rate) == 0.0):
            raise ValueError(f"segment {i}: a spin needs a non-zero commanded rate (rad/s)")
        out.append(Segment(mounting=p, kind=kind, tau=ts - 0.5 * (ts[0] + ts[-1]),
                           rate_cmd=float(rate or 0.0), source_index=i,
                           y_f=y_f if with_data else None, y_w=y_w if with_data else None,
                           temp=None if temp is None else temp[idx],
                           t_start=float(ts[0]) if ts.size else 0.0, t_end=float(ts[-1]) if ts.size else 0.0))
    if not out:
        raise ValueError("the recording has no steady segments to fit")
    return out


def noise_from_differences(segments: list[Segment]) -> np.ndarray:
    """Per-channel white-noise std (accel 3, gyro 3) from third differences of the samples, which cancel the
    slow gravity rotation of a spin: var(d^3 y) = 20 sigma^2 for white noise."""
    acc = np.zeros(6)
    count = 0
    for s in segments:
        if s.y_f is None or s.n < 8:
            continue
        y = np.hstack([s.y_f, s.y_w])
        d3 = np.diff(y, n=3, axis=0)
        acc += (d3**2).sum(axis=0)
        count += d3.shape[0]
    if count == 0:
        raise ValueError("no samples to estimate the noise from")
    return np.sqrt(acc / count / 20.0)


# ----------------------------------------------------------------------------------------------- initial values
def _tone(tau, y, omega):
    X = np.column_stack([np.ones_like(tau), np.cos(omega * tau), np.sin(omega * tau)])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    return coef, float(np.sum((X @ coef) ** 2))


def spin_rate(tau: np.ndarray, f: np.ndarray, omega0: float) -> float:
    """Spin rate (rad/s, signed as omega0) maximising the energy of a least-squares fit of the accelerometers
    on [1, cos, sin] (the single-tone ML estimator, algorithms.md 2.2 step 2), searched within one spectral
    lobe (2 pi / T) of omega0, first on a grid, then by a bounded scalar search."""
    from scipy.optimize import minimize_scalar

    span = tau[-1] - tau[0]
    lobe = 2 * np.pi / span
    sign = 1.0 if omega0 >= 0 else -1.0
    w0 = abs(omega0)
    grid = w0 + lobe * np.linspace(-1.0, 1.0, 21)
    grid = grid[grid > 0.1 * lobe]
    energies = [_tone(tau, f, w)[1] for w in grid]
    best = grid[int(np.argmax(energies))]
    step = grid[1] - grid[0]
    res = minimize_scalar(lambda w: -_tone(tau, f, w)[1], bounds=(best - step, best + step), method="bounded",
                          options={"xatol": 1e-10 * max(w0, 1.0)})
    return sign * float(res.x)


def initial_state(model: BatchModel, S_f, b_f, S_w, b_w, lever_arm_m=None) -> State:
    """Nuisance parameters (mounting frames, phases, rates, stop angles, tilt) from the data calibrated with
    a starting calibration (S, b in the model's gauge): rates by the single-tone fit, frames and phases from
    the first harmonic of the accelerometers (physics convention of the module docstring)."""
    g = model.site.gravity
    K_f = np.linalg.inv(S_f)
    K_f = (model.B @ gauge_coordinates(K_f, model.gauge)).reshape(3, 3)
    K_w = np.linalg.inv(S_w)
    st = State(K_f=K_f, c_f=-K_f @ b_f, K_w=K_w, c_w=-K_w @ b_w, beta=0.0,
               r=np.zeros(3) if lever_arm_m is None else np.asarray(lever_arm_m, float).copy(),
               C={}, d={}, phi={}, omega={}, harm={}, theta={})
    cal = [(s.y_f @ S_f.T + b_f, s.y_w @ S_w.T + b_w) for s in model.segments]
    tilts = []
    # spins first: they define each mounting's frame; the longest spin of a mounting sets its phase origin
    order = sorted((k for k, s in enumerate(model.segments) if s.kind == "spin"), key=lambda k: -model.segments[k].n)
    for k in order:
        s = model.segments[k]
        f, w = cal[k]
        w_mean = w.mean(axis=0)
        omega0 = np.linalg.norm(w_mean) * np.sign(s.rate_cmd)
        om = spin_rate(s.tau, f, omega0)
        coef, _ = _tone(s.tau, f, om)
        A, R, I = coef
        if s.mounting not in st.C:
            e2 = R / np.linalg.norm(R)
            e3 = -I / np.linalg.norm(I)
            e1 = np.cross(e2, e3)
            e1 /= np.linalg.norm(e1)
            e3 = np.cross(e1, e2)
            st.C[s.mounting] = np.column_stack([e1, e2, e3])
            phi = 0.0
        else:
            C = st.C[s.mounting]
            phi = float(np.arctan2(-R @ C[:, 2], R @ C[:, 1]))
        st.phi[k], st.omega[k], st.harm[k] = phi, om, np.zeros((model.harmonics, 2))
        tilts.append(np.arcsin(np.clip((A @ st.C[s.mounting][:, 0]) / g, -1, 1)))
    st.beta = float(np.mean(tilts)) if tilts else 0.0
    for k, s in enumerate(model.segments):
        if s.kind != "stop":
            continue
        f_mean = cal[k][0].mean(axis=0)
        if s.mounting in st.C:
            C = st.C[s.mounting]
            st.theta[k] = float(np.arctan2(-f_mean @ C[:, 2], f_mean @ C[:, 1]))
        else:
            st.d[k] = f_mean / np.linalg.norm(f_mean)
    return st
