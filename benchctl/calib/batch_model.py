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
from scipy.spatial.transform import Rotation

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
    Data (raw y_f, y_w) is optional: the bound needs only the times."""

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

    def __post_init__(self):
        self.n = int(np.size(self.tau))
        if self.kind == "stop" and self.y_f is not None:
            self.mean_f, self.mean_w = self.y_f.mean(axis=0), self.y_w.mean(axis=0)
            self.scatter = np.concatenate([((self.y_f - self.mean_f) ** 2).sum(axis=0),
                                           ((self.y_w - self.mean_w) ** 2).sum(axis=0)])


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

    def copy(self) -> "State":
        return State(self.K_f.copy(), self.c_f.copy(), self.K_w.copy(), self.c_w.copy(), float(self.beta),
                     self.r.copy(), {k: v.copy() for k, v in self.C.items()},
                     {k: v.copy() for k, v in self.d.items()}, dict(self.phi), dict(self.omega),
                     {k: v.copy() for k, v in self.harm.items()}, dict(self.theta))


# ----------------------------------------------------------------------------------------------- model
@dataclass
class BatchModel:
    """Parameter layout, model values and Jacobians for a list of segments."""

    segments: list[Segment]
    site: Site
    gauge: str = "symmetric"
    lever_arm: bool = False
    harmonics: int = 0
    spin_mountings: set = field(init=False, default_factory=set)  # mountings with a spin (frame parameters)

    def __post_init__(self):
        self.B = gauge_basis(self.gauge)
        self.spin_mountings = {s.mounting for s in self.segments if s.kind == "spin"}
        H = self.harmonics
        names = list(GLOBAL_NAMES) + ([f"lever arm {a}" for a in "xyz"] if self.lever_arm else [])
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
        self.names = names
        self.n_params = len(names)
        self.beta_col = 21
        self.r_cols = np.arange(22, 25) if self.lever_arm else np.arange(0)

    # -- columns ---------------------------------------------------------------------------------------
    def columns(self, k: int) -> np.ndarray:
        """Parameter columns segment k depends on: globals, its mounting's, its own."""
        s = self.segments[k]
        parts = [np.arange(self.n_global)]
        if s.mounting in self.mount_cols:
            parts.append(self.mount_cols[s.mounting])
        parts.append(self.seg_cols[k])
        return np.concatenate(parts)

    # -- signals and their derivatives ------------------------------------------------------------------
    def signals(self, k: int, st: State, jac: bool = True):
        """True f_z, w_z (N,3) of segment k (N = 1 for a stop) and, with ``jac``, their derivatives with
        respect to the non-calibration columns of ``columns(k)`` (N,3,m), m = len(columns) - 21."""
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

        cols = self.columns(k)
        m = cols.size - 21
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
    def raw_model(self, k: int, st: State):
        """Modelled raw y_f, y_w (N,3) of segment k (N = 1 for a stop)."""
        f, w, _, _ = self.signals(k, st, jac=False)
        return f @ st.K_f.T + st.c_f, w @ st.K_w.T + st.c_w

    def jacobian(self, k: int, st: State):
        """The full Jacobian of the raw model of segment k, (N,6,len(columns(k))) (accel rows, then gyro);
        for tests and checks only: the solver uses the block formulas of ``normal_equations``."""
        f, w, df, dw = self.signals(k, st, jac=True)
        n, m = f.shape[0], df.shape[2]
        J = np.zeros((n, 6, 21 + m))
        Kfull = np.zeros((n, 3, 9))
        for i in range(3):
            Kfull[:, i, 3 * i:3 * i + 3] = f
            J[:, 3 + i, 9 + 3 * i:12 + 3 * i] = w
        J[:, :3, 0:6] = Kfull @ self.B
        J[:, :3, 6:9] = np.eye(3)
        J[:, 3:, 18:21] = np.eye(3)
        J[:, :3, 21:] = np.einsum("ij,njm->nim", st.K_f, df)
        J[:, 3:, 21:] = np.einsum("ij,njm->nim", st.K_w, dw)
        return J

    def _segment_blocks(self, k: int, st: State, wt: np.ndarray, data):
        """Normal-equation blocks of one segment over columns(k): J^T W J and J^T W res (W = diag(wt^2) per
        channel), from the structure y_f = K_f f + c_f, y_w = K_w w + c_w without forming J: the K block of
        channel i is the signal itself, so its products reduce to 3x3 moment sums."""
        f, w, df, dw = self.signals(k, st, jac=True)
        res = None
        if data is not None:
            res = np.concatenate([data[0] - (f @ st.K_f.T + st.c_f), data[1] - (w @ st.K_w.T + st.c_w)], axis=1)
        m = df.shape[2]
        Pf = np.matmul(st.K_f, df)  # (N,3,m)
        Pw = np.matmul(st.K_w, dw)
        ncol = 21 + m
        A = np.zeros((ncol, ncol))
        gvec = np.zeros(ncol)
        W2 = wt**2
        for sig, P, kcols, ccols, basis, ch in (
            (f, Pf, slice(0, 6), slice(6, 9), self.B, slice(0, 3)),
            (w, Pw, slice(9, 18), slice(18, 21), None, slice(3, 6)),
        ):
            w2 = W2[ch]
            M = sig.T @ sig  # (3,3) moment
            msum = sig.sum(axis=0)
            AKK = np.zeros((9, 9))
            AKc = np.zeros((9, 3))
            for i in range(3):
                AKK[3 * i:3 * i + 3, 3 * i:3 * i + 3] = w2[i] * M
                AKc[3 * i:3 * i + 3, i] = w2[i] * msum
            Pw2 = P * w2[None, :, None]
            n = sig.shape[0]
            AKn = (sig.T @ Pw2.reshape(n, 3 * m)).reshape(3, 3, m).transpose(1, 0, 2).reshape(9, m)
            Acn = Pw2.sum(axis=0)  # (3,m)
            Ann = P.reshape(-1, m).T @ Pw2.reshape(-1, m)
            Acc = np.diag(w2 * n)
            if basis is not None:
                AKK, AKc, AKn = basis.T @ AKK @ basis, basis.T @ AKc, basis.T @ AKn
            A[kcols, kcols] += AKK
            A[kcols, ccols] += AKc
            A[ccols, kcols] += AKc.T
            A[ccols, ccols] += Acc
            A[kcols, 21:] += AKn
            A[21:, kcols] += AKn.T
            A[ccols, 21:] += Acn
            A[21:, ccols] += Acn.T
            A[21:, 21:] += Ann
            if res is not None:
                rw = res[:, ch] * w2  # (N,3)
                gK = (rw.T @ sig).ravel()
                gvec[kcols] += gK if basis is None else basis.T @ gK
                gvec[ccols] += rw.sum(axis=0)
                gvec[21:] += rw.ravel() @ P.reshape(-1, m)
        return A, gvec, res

    def normal_equations(self, st: State, sigma: np.ndarray, jac: bool = True, kinds=("stop", "spin")):
        """Whitened normal equations A = J^T J, g = J^T r (r = (y - h)/sigma), the cost sum r^2 and the
        per-channel residual sums of squares (unweighted). sigma: 6 per-channel noise std (accel, gyro).
        Without data (planning) only A is meaningful; ``kinds`` restricts the sums to stops or spins."""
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
        cost = float(np.sum(rss * wt**2))
        return A, g, cost, rss

    # -- parameter updates ---------------------------------------------------------------------------------
    def retract(self, st: State, dx: np.ndarray) -> State:
        """The state moved by a step dx over the parameter columns (rotations multiplicatively)."""
        out = st.copy()
        out.K_f = out.K_f + (self.B @ dx[0:6]).reshape(3, 3)
        out.c_f = out.c_f + dx[6:9]
        out.K_w = out.K_w + dx[9:18].reshape(3, 3)
        out.c_w = out.c_w + dx[18:21]
        out.beta = out.beta + dx[21]
        if self.lever_arm:
            out.r = out.r + dx[22:25]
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
        return out

    def with_options(self, lever_arm: bool | None = None, harmonics: int | None = None) -> "BatchModel":
        return BatchModel(self.segments, self.site, self.gauge,
                          self.lever_arm if lever_arm is None else lever_arm,
                          self.harmonics if harmonics is None else harmonics)

    def adapt_state(self, st: State) -> State:
        """The state with harmonic arrays sized for this model (new harmonics start at zero)."""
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
        return out

    # -- calibration vector -----------------------------------------------------------------------------
    def calibration_of(self, st: State):
        """S_f, b_f, S_w, b_w (and r) from the inverse form, and the Jacobian G of model.py's parameter
        vector (vec_row S_f, b_f, vec_row S_w, b_w[, r]) with respect to the global columns."""
        S_f, S_w = np.linalg.inv(st.K_f), np.linalg.inv(st.K_w)
        b_f, b_w = -S_f @ st.c_f, -S_w @ st.c_w
        nout = 27 if self.lever_arm else 24
        G = np.zeros((nout, self.n_params))
        # dS = -S dK S (row-major vec: vec(A X B) = (A kron B^T) vec X); db = -dS c - S dc
        for S, c, krow, kcols, ccols, brow, basis in (
            (S_f, st.c_f, 0, np.arange(0, 6), np.arange(6, 9), 9, self.B),
            (S_w, st.c_w, 12, np.arange(9, 18), np.arange(18, 21), 21, np.eye(9)),
        ):
            dS = -np.kron(S, S.T) @ basis
            G[krow:krow + 9, kcols] = dS
            G[brow:brow + 3, kcols] = -np.kron(np.eye(3), c) @ dS
            G[brow:brow + 3, ccols] = -S
        if self.lever_arm:
            G[24:27, 22:25] = np.eye(3)
        return S_f, b_f, S_w, b_w, (st.r.copy() if self.lever_arm else None), G


def _perpendicular_basis(d: np.ndarray):
    """Two unit vectors completing d to an orthonormal basis."""
    a = np.eye(3)[np.argmin(np.abs(d))]
    t1 = np.cross(d, a)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(d, t1)


# ----------------------------------------------------------------------------------------------- recordings
def segments_from_recording(recording, with_data: bool = True) -> list[Segment]:
    """Model segments from a recording's experiment (``experiment.as_experiment``: a Recording, or anything
    with t, accel, gyro and segments carrying mounting, kind, start, end, rate). Mountings are renumbered 0..
    in order of appearance."""
    exp = as_experiment(recording)
    exp.require_turntable("batch (mle, crlb)")
    mounting_index: dict = {}
    out = []
    for i, seg in enumerate(exp.segments):
        kind = seg.kind
        ts, y_f, y_w = exp.samples(seg)
        if ts.size < 3:
            raise ValueError(f"segment {i} ({kind}, mounting {seg.mounting}): fewer than 3 samples")
        p = mounting_index.setdefault(seg.mounting, len(mounting_index))
        rate = seg.rate
        if kind == "spin" and (rate is None or float(rate) == 0.0):
            raise ValueError(f"segment {i}: a spin needs a non-zero commanded rate (rad/s)")
        out.append(Segment(mounting=p, kind=kind, tau=ts - 0.5 * (ts[0] + ts[-1]),
                           rate_cmd=float(rate or 0.0), source_index=i,
                           y_f=y_f if with_data else None, y_w=y_w if with_data else None))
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
