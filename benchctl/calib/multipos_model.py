"""The multi-position model: static poses and the motions between them, with its analytic Jacobian.

One model serves the solver (``multipos.py``) and its Cramer-Rao bound, so the bound is the Fisher information of
exactly what is fitted. Calibration (DESIGN.md 3, 8): f = S_f f' + b_f, w = S_w w' + b_w + G f.

Unknowns. S_f in the gauge's 6-dimensional subspace (symmetric or upper triangular: the poses fix it only up to
a rotation) or, for a Ferraris plan whose poses are taken as the exact +-x, +-y, +-z of a box, all 9 entries (the
box is then the frame); b_f; S_w (9, in the accelerometer frame); b_w; optionally G (9). Per *node* a gravity
direction d (unit vector, 2 degrees of freedom): a node is a pose, poses joined by a rotation about the vertical
(which leaves gravity where it was), or a rotation about the vertical that does not start or end at a pose.
Per motion about the vertical with no known angle, its angle phi; per isolated fixed-axis motion with a known
angle, its axis a (2 degrees of freedom).

Residuals, each whitened by its noise:

* pose accelerometer mean: ybar_f - S_f^-1 (g d - b_f), sigma_f / sqrt(N) per channel (|f| = g);
* pose gyro mean: ybar_w - S_w^-1 (w_E - b_w - G g d), sigma_w / sqrt(N); w_E the Earth rate along the vertical
  when the site models it;
* rotation about the vertical (a vertical shaft, or a rotation whose gravity direction stays put): the
  integrated calibrated rate W = sum_n c_n w_n (trapezoid) against phi d: the axis is the node's vertical;
  phi is the known angle (imucal's 360 deg; the table feedback) or a parameter. Its noise covariance is
  sum c_n^2 S_w Sigma_w S_w^T. An isolated one also measures its node by its accelerometer mean;
* any other motion between two poses (by hand, Tedaldi, Pretto & Menegatti 2014): the gravity direction of
  the pose before, carried by the integrated calibrated gyro, against the pose after. With the true net
  rotation R* a free nuisance, the maximum-likelihood residual is eps = (R^T d_i) x d_j (first order: the
  least rotation error that joins them), in the two directions across R^T d_i, whitened by the covariance
  of the integrated rotation error (``strapdown`` module docstring);
* an isolated fixed-axis motion with a known angle: W against phi a (its norm carries the scale).

The accelerometers during motions are not used (a hand accelerates the IMU). Of the Earth rate only the vertical
part is modelled: the horizontal part needs each pose's unknown azimuth. It is about 4e-5 rad/s at mid
latitudes: below what a MEMS gyro's bias can be told to from such a plan (the Ferraris Monte Carlo gives the
same J's with and without it in the truth), not below a tactical-grade gyro's (not done).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from benchctl.calib import strapdown as sd
from benchctl.calib.batch_model import gauge_basis
from benchctl.calib.experiment import EARTH_RATE_RAD_S

N_CAL = 24  # S_f (as 9 in the output vector), b_f, S_w, b_w
# residual groups (each its own noise multiplier in the solver's variance components): a motion's group
_GROUP = {"vertical": "rotation", "angle": "rotation", "transport": "transport"}


def tangent_basis(d: np.ndarray) -> np.ndarray:
    """(3,2): two unit vectors completing the unit vector d to an orthonormal basis."""
    a = np.eye(3)[np.argmin(np.abs(d))]
    t1 = sd.cross(d, a)
    t1 /= np.sqrt(t1 @ t1)
    out = np.empty((3, 2))
    out[:, 0], out[:, 1] = t1, sd.cross(d, t1)
    return out


def _mat9(x: np.ndarray) -> np.ndarray:
    """M(x) (3,9) with dS x = M(x) vec_row(dS)."""
    out = np.zeros((3, 9))
    out[0, 0:3], out[1, 3:6], out[2, 6:9] = x, x, x
    return out


# ----------------------------------------------------------------------------------------------- data
@dataclass
class PoseData:
    mean_f: np.ndarray
    mean_w: np.ndarray
    n: int
    node: int
    tau: float = 0.0  # mean sample time from the experiment's reference time (s), for the bias drift


@dataclass
class MotionData:
    """One motion's samples and its role. kind: 'vertical' (W = phi d), 'transport' (Tedaldi), 'angle'
    (isolated, known angle, W = phi a)."""

    kind: str
    t: np.ndarray
    y_w: np.ndarray
    y_f: np.ndarray
    angle: float | None
    node: int | None = None  # vertical: the node whose d is the axis; transport: None
    before: int | None = None  # transport: pose indices
    after: int | None = None
    own_node: bool = False  # vertical and isolated: its accelerometer mean measures its node
    axis0: np.ndarray | None = None  # angle: starting axis
    weights: np.ndarray = field(init=False)

    def __post_init__(self):
        self.weights = sd.trapezoid_weights(self.t)
        self.A = self.weights @ self.y_w  # sum c_n y_w,n (raw rad)
        self.B = self.weights @ self.y_f  # sum c_n y_f,n
        self.T = float(self.weights.sum())
        self.T2 = float(self.weights @ self.weights)
        self.n = len(self.t)
        self.t_rel = self.t - self.t[0]  # times from the model's reference (Model.set_reference_time)
        self.Tt = float(self.weights @ self.t_rel)
        self.tau = float(self.t_rel.mean())
        if self.own_node:
            self.mean_f = self.y_f.mean(axis=0)
            self.sigma_f = np.maximum(self.y_f.std(axis=0, ddof=1), 1e-12)


# ----------------------------------------------------------------------------------------------- state
@dataclass
class State:
    S_f: np.ndarray
    b_f: np.ndarray
    S_w: np.ndarray
    b_w: np.ndarray
    G: np.ndarray
    d: np.ndarray  # (nodes, 3) unit gravity (up) directions
    phi: dict  # motion index -> angle (rad) where it is a parameter
    axis: dict  # motion index -> unit axis where it is a parameter
    k_f: np.ndarray = field(default_factory=lambda: np.zeros(3))  # bias drift rates (model.drift)
    k_w: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def copy(self) -> "State":
        return State(self.S_f.copy(), self.b_f.copy(), self.S_w.copy(), self.b_w.copy(), self.G.copy(),
                     self.d.copy(), dict(self.phi), {k: v.copy() for k, v in self.axis.items()}, self.k_f.copy(),
                     self.k_w.copy())


@dataclass
class Model:
    """Parameter layout, residuals and the analytic Jacobian (module docstring)."""

    poses: list[PoseData]
    motions: list[MotionData]
    n_nodes: int
    gravity: float
    sigma_f: np.ndarray  # raw accelerometer white noise per sample, 3 channels
    sigma_w: np.ndarray
    gauge: str = "symmetric"  # or 'box': S_f free (9), the frame fixed by the box_axes prior
    g_sensitivity: bool = False
    gyro: bool = True  # False: the accelerometer alone (poses' accelerometer means)
    earth_up_rad_s: float = 0.0  # Earth rate along the vertical, when modelled
    drift: bool = False  # biases drift linearly in time: b(t) = b + k (t - t_ref); k_f m/s^2/s, k_w rad/s/s
    box_axes: dict = field(default_factory=dict)  # node -> its box axis (Ferraris plan): a prior on d
    box_sigma_rad: float = 1e-3  # 1-sigma of a node's tilt from its box axis
    offset_f: np.ndarray = field(default_factory=lambda: np.zeros(3))  # raw offsets taken off the data: the
    offset_w: np.ndarray = field(default_factory=lambda: np.zeros(3))  # biases of the state are of y - offset
    group_scale: dict = field(default_factory=dict)  # residual group -> noise multiplier (variance components)
    whitening: dict = field(default_factory=dict)  # motion index -> frozen whitening matrix (see freeze_weights)

    def __post_init__(self):
        self.B = np.eye(9) if self.gauge == "box" else gauge_basis(self.gauge)
        nf = self.B.shape[1]
        cols, names = {}, []

        def add(key, n, label):
            cols[key] = slice(len(names), len(names) + n)
            names.extend(f"{label} {i}" for i in range(n)) if n > 1 else names.append(label)

        add("Sf", nf, "accelerometer matrix")
        add("bf", 3, "accelerometer bias")
        if self.gyro:
            add("Sw", 9, "gyroscope matrix")
            add("bw", 3, "gyroscope bias")
            if self.g_sensitivity:
                add("G", 9, "gyroscope g-sensitivity")
        if self.drift:
            add("kf", 3, "accelerometer bias drift")
            if self.gyro:
                add("kw", 3, "gyroscope bias drift")
        self.n_cal = len(names)
        for k in range(self.n_nodes):
            add(("d", k), 2, f"gravity direction of node {k}")
        if self.gyro:
            for m, mo in enumerate(self.motions):
                if mo.kind == "vertical" and mo.angle is None:
                    add(("phi", m), 1, f"angle of motion {m}")
                if mo.kind == "angle":
                    add(("a", m), 2, f"axis of motion {m}")
        self.cols, self.names, self.n_params = cols, names, len(names)

    # -- helpers -------------------------------------------------------------------------------------------
    def _node_jac(self, J, rows, k, st, M):
        """J[rows, d_k cols] += M (r x 3) @ tangent basis of d_k."""
        if ("d", k) in self.cols:
            J[rows, self.cols[("d", k)]] += M @ tangent_basis(st.d[k])

    def _put(self, J, rows, key, M):
        if key in self.cols:
            J[rows, self.cols[key]] += M

    def groups(self) -> dict:
        """Residual rows of each group ('pose accelerometer', 'pose gyroscope', 'rotation', 'transport')."""
        return self._groups

    def pose_misfit_ss(self, r: np.ndarray):
        """Per pose and channel n (ybar - yhat)^2 (raw units^2) of the accelerometer and (None without the gyros)
        gyro pose means: the share of the fitted mean's misfit in the squared residuals of the pose's samples
        (the rows of :meth:`evaluate`: the poses' accelerometer means first, then their gyro means)."""
        P, sc = len(self.poses), self.group_scale
        f = (r[:3 * P].reshape(P, 3) * self.sigma_f * sc.get("pose accelerometer", 1.0)) ** 2
        if not self.gyro:
            return f, None
        return f, (r[3 * P:6 * P].reshape(P, 3) * self.sigma_w * sc.get("pose gyroscope", 1.0)) ** 2

    def set_reference_time(self, t_ref: float, pose_times: list[float]) -> None:
        """Times of the poses and motions from ``t_ref`` (s): the biases are those at t_ref (the drift model)."""
        self.t_ref = t_ref
        for p, t in zip(self.poses, pose_times):
            p.tau = t - t_ref
        for mo in self.motions:
            mo.t_rel = mo.t - t_ref
            mo.Tt = float(mo.weights @ mo.t_rel)
            mo.tau = float(mo.t.mean() - t_ref)

    def freeze_weights(self, st: State) -> None:
        """Fix each motion's whitening (its noise covariance through S_w and its path, and a transport's two
        directions across R^T d_i) at ``st``: within a fit the weights are constants, so the cost is a sum of
        squares; the solver refreezes them at the optimum until they settle (iteratively reweighted)."""
        paths = self._paths(st)
        self.whitening = {m: self._whitening(mo, st, paths.get(m)) for m, mo in enumerate(self.motions)}

    def _whitening(self, mo: "MotionData", st: State, P=None) -> np.ndarray:
        Sigma = st.S_w @ np.diag(self.sigma_w**2) @ st.S_w.T
        if mo.kind in ("vertical", "angle"):
            return np.linalg.inv(np.linalg.cholesky(mo.T2 * Sigma))
        P = self._path(mo, st) if P is None else P
        R = P[-1]
        v = R.T @ st.d[self.poses[mo.before].node]
        Tv = tangent_basis(v)
        A = sd.sample_sensitivities(self._rates(mo, st)[1], mo.t, P)
        C_rho = R.T @ np.einsum("nij,jk,nlk->il", A, Sigma, A) @ R
        return np.linalg.inv(np.linalg.cholesky(Tv.T @ C_rho @ Tv)) @ Tv.T

    def _rates(self, mo: "MotionData", st: State):
        """Calibrated specific force and rate of a motion's samples."""
        f_cal = mo.y_f @ st.S_f.T + st.b_f + np.outer(mo.t_rel, st.k_f)
        return f_cal, mo.y_w @ st.S_w.T + st.b_w + np.outer(mo.t_rel, st.k_w) + f_cal @ st.G.T

    def _path(self, mo: "MotionData", st: State):
        return sd.attitude_path(self._rates(mo, st)[1], mo.t)

    def _paths(self, st: State) -> dict:
        """Attitude paths of every transport motion at ``st``, integrated together."""
        ms = [m for m, mo in enumerate(self.motions) if mo.kind == "transport"]
        paths = sd.attitude_paths([self._rates(self.motions[m], st)[1] for m in ms],
                                  [self.motions[m].t for m in ms])
        return dict(zip(ms, paths))

    # -- residuals and Jacobian ----------------------------------------------------------------------------
    def evaluate(self, st: State, jac: bool = True):
        """Whitened residuals r (M,) and Jacobian dr/dx (M, n_params) at ``st``."""
        g = self.gravity
        K_f = np.linalg.inv(st.S_f)
        K_w = np.linalg.inv(st.S_w) if self.gyro else None
        n_res = 3 * len(self.poses) * (2 if self.gyro else 1) + 2 * len(self.box_axes)
        if self.gyro:
            n_res += sum(3 * m.own_node + (2 if m.kind == "transport" else 3) for m in self.motions)
        r = np.zeros(n_res)
        J = np.zeros((n_res, self.n_params)) if jac else None
        i = 0
        sc = self.group_scale
        groups = {"pose accelerometer": [], "pose gyroscope": [], "rotation": [], "transport": [], "box tilt": []}

        def accel_mean(mean_f, n_or_w, k, sigma, tau):
            nonlocal i
            rr = slice(i, i + 3)
            w = (np.sqrt(n_or_w) / sigma) / sc.get("pose accelerometer", 1.0)
            yhat = K_f @ (g * st.d[k] - st.b_f - st.k_f * tau)
            r[rr] = (mean_f - yhat) * w
            if jac:
                self._put(J, rr, "Sf", (w[:, None] * (K_f @ _mat9(yhat))) @ self.B)
                self._put(J, rr, "bf", w[:, None] * K_f)
                self._put(J, rr, "kf", w[:, None] * K_f * tau)
                self._node_jac(J, rr, k, st, -w[:, None] * K_f * g)
            groups["pose accelerometer"].extend(range(i, i + 3))
            i += 3

        for p in self.poses:
            accel_mean(p.mean_f, p.n, p.node, self.sigma_f, p.tau)
        if self.gyro:
            for p in self.poses:
                rr = slice(i, i + 3)
                w = (np.sqrt(p.n) / self.sigma_w) / sc.get("pose gyroscope", 1.0)
                d = st.d[p.node]
                gd = g * d
                yhat = K_w @ (self.earth_up_rad_s * d - st.b_w - st.k_w * p.tau - st.G @ gd)
                r[rr] = (p.mean_w - yhat) * w
                if jac:
                    self._put(J, rr, "Sw", w[:, None] * (K_w @ _mat9(yhat)))
                    self._put(J, rr, "bw", w[:, None] * K_w)
                    self._put(J, rr, "kw", w[:, None] * K_w * p.tau)
                    self._put(J, rr, "G", w[:, None] * (K_w @ _mat9(gd)))
                    self._node_jac(J, rr, p.node, st, -w[:, None] * (K_w @ (self.earth_up_rad_s * np.eye(3)
                                                                                - g * st.G)))
                groups["pose gyroscope"].extend(range(i, i + 3))
                i += 3
            paths = self._paths(st)
            for m, mo in enumerate(self.motions):
                if mo.own_node:
                    accel_mean(mo.mean_f, mo.n, mo.node, mo.sigma_f, mo.tau)
                rows_m = self._motion(m, mo, st, r, J, i, jac, paths.get(m))
                groups[_GROUP[mo.kind]].extend(range(i, i + rows_m))
                i += rows_m
        for k, axis in sorted(self.box_axes.items()):  # the Ferraris prior: each node near its box axis
            rr = slice(i, i + 2)
            Te = tangent_basis(axis).T / (self.box_sigma_rad * sc.get("box tilt", 1.0))
            r[rr] = Te @ (st.d[k] - axis)
            if jac:
                self._node_jac(J, rr, k, st, Te)
            groups["box tilt"].extend(range(i, i + 2))
            i += 2
        self._groups = {k: np.array(v, int) for k, v in groups.items()}
        return r, J

    def _sum_rate(self, mo: MotionData, st: State) -> np.ndarray:
        """W = sum c_n w_n with the calibration of ``st`` (rad)."""
        return (st.S_w @ mo.A + st.b_w * mo.T + st.k_w * mo.Tt
                + st.G @ (st.S_f @ mo.B + st.b_f * mo.T + st.k_f * mo.Tt))

    def _motion(self, m, mo: MotionData, st: State, r, J, i, jac, P=None) -> int:
        if m not in self.whitening:
            self.whitening[m] = self._whitening(mo, st)
        Li = self.whitening[m] / self.group_scale.get(_GROUP[mo.kind], 1.0)
        if mo.kind in ("vertical", "angle"):
            rr = slice(i, i + 3)
            axis = st.d[mo.node] if mo.kind == "vertical" else st.axis[m]
            phi = mo.angle if mo.angle is not None else st.phi[m]
            earth = self.earth_up_rad_s * mo.T * st.d[mo.node] if mo.kind == "vertical" else 0.0
            W = self._sum_rate(mo, st)
            r[rr] = Li @ (W - earth - phi * axis)
            if jac:
                fsum = st.S_f @ mo.B + st.b_f * mo.T + st.k_f * mo.Tt
                self._put(J, rr, "Sw", Li @ _mat9(mo.A))
                self._put(J, rr, "bw", Li * mo.T)
                self._put(J, rr, "G", Li @ _mat9(fsum))
                self._put(J, rr, "Sf", (Li @ st.G @ _mat9(mo.B)) @ self.B)
                self._put(J, rr, "bf", Li @ st.G * mo.T)
                self._put(J, rr, "kw", Li * mo.Tt)
                self._put(J, rr, "kf", Li @ st.G * mo.Tt)
                if mo.kind == "vertical":
                    self._node_jac(J, rr, mo.node, st, -Li * (phi + self.earth_up_rad_s * mo.T))
                    self._put(J, rr, ("phi", m), -(Li @ axis)[:, None])
                else:
                    self._put(J, rr, ("a", m), -phi * Li @ tangent_basis(axis))
            return 3
        # transport (Tedaldi): the calibrated rate integrated through the motion (P)
        f_cal = self._rates(mo, st)[0]
        P = self._path(mo, st) if P is None else P
        R = P[-1]
        di, dj = st.d[self.poses[mo.before].node], st.d[self.poses[mo.after].node]
        v = R.T @ di
        rr = slice(i, i + 2)
        r[rr] = Li @ sd.cross(v, dj)
        if jac:
            A = sd.sample_sensitivities(self._rates(mo, st)[1], mo.t, P)
            M0, M_y, M_f = sd.sensitivity_sums(A, mo.y_w, f_cal)
            AG = A @ st.G  # dw = G df, df = dS_f y_f + db_f (+ dk_f t)
            MG0, M_u = sd.sensitivity_sums(AG, mo.y_f)
            D = -Li @ sd.skew(dj) @ sd.skew(v) @ R.T  # d r / d (sum A dw) in the start frame
            self._put(J, rr, "Sw", D @ M_y)
            self._put(J, rr, "bw", D @ M0)
            self._put(J, rr, "G", D @ M_f)
            self._put(J, rr, "Sf", (D @ M_u) @ self.B)
            self._put(J, rr, "bf", D @ MG0)
            if self.drift:
                self._put(J, rr, "kw", D @ np.einsum("n,nij->ij", mo.t_rel, A))
                self._put(J, rr, "kf", D @ np.einsum("n,nij->ij", mo.t_rel, AG))
            self._node_jac(J, rr, self.poses[mo.before].node, st, -Li @ sd.skew(dj) @ R.T)
            self._node_jac(J, rr, self.poses[mo.after].node, st, Li @ sd.skew(v))
        return 2

    # -- updates -------------------------------------------------------------------------------------------
    def retract(self, st: State, dx: np.ndarray) -> State:
        out = st.copy()
        c = self.cols
        out.S_f = out.S_f + (self.B @ dx[c["Sf"]]).reshape(3, 3)
        out.b_f = out.b_f + dx[c["bf"]]
        if "kf" in c:
            out.k_f = out.k_f + dx[c["kf"]]
        if "kw" in c:
            out.k_w = out.k_w + dx[c["kw"]]
        if self.gyro:
            out.S_w = out.S_w + dx[c["Sw"]].reshape(3, 3)
            out.b_w = out.b_w + dx[c["bw"]]
            if self.g_sensitivity:
                out.G = out.G + dx[c["G"]].reshape(3, 3)
        for k in range(self.n_nodes):
            if ("d", k) in c:
                u = out.d[k] + tangent_basis(out.d[k]) @ dx[c[("d", k)]]
                out.d[k] = u / np.linalg.norm(u)
        for key, cols in c.items():
            if isinstance(key, tuple) and key[0] == "phi":
                out.phi[key[1]] += float(dx[cols][0])
            elif isinstance(key, tuple) and key[0] == "a":
                u = out.axis[key[1]] + tangent_basis(out.axis[key[1]]) @ dx[cols]
                out.axis[key[1]] = u / np.linalg.norm(u)
        return out

    def calibration_of(self, st: State):
        """(S_f, b_f, S_w, b_w, G) of the raw data (the state's biases are those of the offset data)."""
        return (st.S_f, st.b_f - st.S_f @ self.offset_f, st.S_w, st.b_w - st.S_w @ self.offset_w, st.G)

    def output_jacobian(self) -> np.ndarray:
        """d (vec_row S_f, b_f, vec_row S_w, b_w[, vec_row G]) / d parameters (the calibration columns), the
        biases those of the raw data."""
        n_out = N_CAL + (9 if self.g_sensitivity else 0)
        D = np.zeros((n_out, self.n_params))
        c = self.cols
        D[0:9, c["Sf"]] = self.B
        D[9:12, c["bf"]] = np.eye(3)
        D[9:12, c["Sf"]] = -_mat9(self.offset_f) @ self.B  # b = b' - S offset
        if self.gyro:
            D[12:21, c["Sw"]] = np.eye(9)
            D[21:24, c["bw"]] = np.eye(3)
            D[21:24, c["Sw"]] = -_mat9(self.offset_w)
            if self.g_sensitivity:
                D[24:33, c["G"]] = np.eye(9)
        return D


def earth_up(site) -> float:
    """The Earth rate along the local vertical at the site (rad/s), zero when it is not modelled."""
    return EARTH_RATE_RAD_S * np.sin(np.radians(site.latitude_deg or 0.0)) if site.earth_rate else 0.0
