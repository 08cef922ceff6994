"""Attitude from integrated angular rate, vectorised over samples (for the multi-position solver and its scores).

A motion's samples w_0 .. w_N (rad/s, calibrated, body frame) at times t_0 .. t_N are integrated interval by
interval: the rotation vector of interval n is the trapezoidal increment with its Euler-Maclaurin end correction
(the rate's curvature: a hand's fast moves at 100 Hz leave 1e-5 in the gyro scale without it) plus the coning
term (Savage's two-sample form, as in ekf.py):

    phi_n = (w_{n-1} + w_n) / 2 dt_n - (w'_n - w'_{n-1}) dt_n^2 / 12 + (w_{n-1} x w_n) dt_n^2 / 12,
    E_n = exp([phi_n x])

and the attitude of the body at sample n relative to sample 0 is P_n = E_1 ... E_n (a vector fixed in the world
reads v_n = P_n^T v_0 in the body). Products are formed with a parallel prefix scan (log2 N batched 3x3
products), not a Python loop.

Sensitivity (first order): with every sample rate perturbed by dw_n, the end attitude moves to
P_N exp([d rho x]) with d rho = P_N^T sum_n A_n dw_n (:func:`sample_sensitivities`, exact for these increments;
A_n ~ c_n P_n, c_n the trapezoid weights); :func:`sensitivity_sums` makes it linear in the calibration.
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """[v x] for one vector (3,) or many (N,3) -> (3,3) or (N,3,3)."""
    v = np.asarray(v, float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (numpy's cross without its axis bookkeeping, which dominates on small arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """exp([phi x]) for rotation vectors (3,) or (N,3) (Rodrigues, series near zero)."""
    phi = np.asarray(phi, float)
    single = phi.ndim == 1
    p = np.atleast_2d(phi)
    a2 = np.einsum("ij,ij->i", p, p)
    a = np.sqrt(a2)
    small = a < 1e-4
    safe = np.where(small, 1.0, a)
    sinc = np.where(small, 1.0 - a2 / 6.0 + a2 * a2 / 120.0, np.sin(a) / safe)
    cosc = np.where(small, 0.5 - a2 / 24.0 + a2 * a2 / 720.0, (1.0 - np.cos(a)) / np.where(small, 1.0, a2))
    K = skew(p)
    R = np.eye(3) + sinc[:, None, None] * K + cosc[:, None, None] * (K @ K)
    return R[0] if single else R


def log_so3(R: np.ndarray) -> np.ndarray:
    """The rotation vector of a rotation matrix (3,3) (angle in [0, pi])."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def increments(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation vectors (N-1,3) of the intervals between samples (module docstring): the trapezoid with its
    Euler-Maclaurin end correction - dt^2 (w'_n - w'_{n-1}) / 12 (rate derivatives by central differences; none
    on the first and last interval), plus the coning term."""
    dt = np.diff(t)[:, None]
    w0, w1 = w[:-1], w[1:]
    phi = 0.5 * (w0 + w1) * dt + cross(w0, w1) * dt**2 / 12.0
    if len(t) > 3:
        phi[1:-1] -= _end_correction(w, dt)
    return phi


def _end_correction(w: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """dt^2 (w'_n - w'_{n-1}) / 12 for the inner intervals 1..N-3, with w'_k = (w_{k+1} - w_{k-1}) / (2 dt)
    (uniform sampling assumed within a motion): dt (w_{n+1} - w_n - w_{n-1} + w_{n-2}) / 24."""
    h = dt[1:-1]
    return h * (w[3:] - w[2:-1] - w[1:-2] + w[:-3]) / 24.0


def trapezoid_weights(t: np.ndarray) -> np.ndarray:
    """c_n dt_n of each sample in the trapezoidal sum: sum_n weights_n w_n ~ integral of w (s)."""
    dt = np.diff(t)
    c = np.zeros(len(t))
    c[:-1] += 0.5 * dt
    c[1:] += 0.5 * dt
    return c


def prefix_products(E: np.ndarray) -> np.ndarray:
    """P_k = E_0 E_1 ... E_k along the second-to-last-but-one axis of (..., M, 3, 3) rotations (Hillis-Steele
    scan: log2 M batched products)."""
    P = np.array(E, float, copy=True)
    step, M = 1, P.shape[-3]
    while step < M:
        P[..., step:, :, :] = P[..., :-step, :, :] @ P[..., step:, :, :]
        step *= 2
    return P


def attitude_paths(w_list: list[np.ndarray], t_list: list[np.ndarray]) -> list[np.ndarray]:
    """:func:`attitude_path` of several motions at once (padded to the longest with identities)."""
    if not w_list:
        return []
    L = max(len(t) for t in t_list)
    E = np.broadcast_to(np.eye(3), (len(t_list), L, 3, 3)).copy()
    for k, (w, t) in enumerate(zip(w_list, t_list)):
        if len(t) > 1:
            E[k, 1:len(t)] = exp_so3(increments(w, t))
    P = prefix_products(E)
    return [P[k, :len(t)] for k, t in enumerate(t_list)]


def net_rotations(w_list: list[np.ndarray], t_list: list[np.ndarray]) -> np.ndarray:
    """:func:`net_rotation` of several motions at once, (K,3,3)."""
    L = max(len(t) for t in t_list)
    E = np.broadcast_to(np.eye(3), (len(t_list), max(L - 1, 1), 3, 3)).copy()
    incs = [increments(w, t) for w, t in zip(w_list, t_list)]
    flat = exp_so3(np.concatenate(incs)) if incs else np.zeros((0, 3, 3))
    i = 0
    for k, inc in enumerate(incs):
        E[k, :len(inc)] = flat[i:i + len(inc)]
        i += len(inc)
    while E.shape[1] > 1:
        if E.shape[1] % 2:
            E = np.concatenate([E, np.broadcast_to(np.eye(3), (len(E), 1, 3, 3))], axis=1)
        E = E[:, 0::2] @ E[:, 1::2]
    return E[:, 0]


def attitude_path(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """P_n (N,3,3): the body attitude at each sample relative to the first (P_0 = I)."""
    out = np.empty((len(t), 3, 3))
    out[0] = np.eye(3)
    if len(t) > 1:
        out[1:] = prefix_products(exp_so3(increments(w, t)))
    return out


def net_rotation(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """P_N: the body attitude at the last sample relative to the first (pairwise reduction)."""
    if len(t) < 2:
        return np.eye(3)
    E = exp_so3(increments(w, t))
    while len(E) > 1:
        if len(E) % 2:
            E = np.concatenate([E, np.eye(3)[None]])
        E = E[0::2] @ E[1::2]
    return E[0]


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """J_r(phi) (N,3,3): exp(phi + d) = exp(phi) exp(J_r(phi) d) to first order (series: |phi| is one sample's
    increment, well below 1 rad)."""
    K = skew(phi)
    return np.eye(3) - 0.5 * K + (K @ K) / 6.0


def sample_sensitivities(w: np.ndarray, t: np.ndarray, P: np.ndarray) -> np.ndarray:
    """A_n (N,3,3) with d rho = P_N^T sum_n A_n dw_n: how a change dw_n of each sample's rate moves the end
    attitude P_N -> P_N exp([d rho x]) (P: the path of :func:`attitude_path`). Exact to first order for the
    trapezoid-plus-coning increments: interval n moves the end by P_n J_r(phi_n) d phi_n, and
    d phi_n = (dw_{n-1} + dw_n) dt / 2 + (dw_{n-1} x w_n + w_{n-1} x dw_n) dt^2 / 12."""
    A = np.zeros((len(t), 3, 3))
    if len(t) < 2:
        return A
    dt = np.diff(t)[:, None, None]
    B = P[1:] @ right_jacobian(increments(w, t))  # (N-1,3,3): P_n J_r(phi_n) for intervals n = 1..N-1
    eye = np.eye(3)
    A[1:] += B @ (0.5 * dt * eye + dt**2 / 12.0 * skew(w[:-1]))  # dw_n as the interval's end sample
    A[:-1] += B @ (0.5 * dt * eye - dt**2 / 12.0 * skew(w[1:]))  # dw_n as its start sample
    if len(t) > 3:  # the end correction of inner interval n (1..N-3) weighs w_{n-2}, w_{n-1}, w_n, w_{n+1}
        Bc = B[1:-1] * (dt[1:-1] / 24.0)
        A[3:] -= Bc
        A[2:-1] += Bc
        A[1:-2] += Bc
        A[:-3] -= Bc
    return A


def sensitivity_sums(A: np.ndarray, *regressors: np.ndarray):
    """For sample sensitivities A (N,3,3) (:func:`sample_sensitivities`): M0 = sum A_n (3,3) and, per regressor
    x (N,3), M_x (3,9) with M_x[:, 3i+j] = sum A_n[:, i] x_n[j], so that sum A_n (dS x_n) = M_x vec_row(dS)."""
    out = [A.sum(axis=0)]
    for x in regressors:
        out.append(np.einsum("nai,nj->aij", A, x).reshape(3, 9))
    return out
