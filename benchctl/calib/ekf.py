"""Parusnikov's generalized (extended) Kalman filter (seed paper section 3; algorithms.md section 4).

The filter runs through the continuous record of every mounting (stops, ramps and spins):

* **Attitude** L~ (IMU z -> local level n, ENU) is propagated by Poisson's equation dL/dt = L [w~ x] with the
  *corrected* rate w~ = S_w w' + b_w of the current estimate, at the full sample rate: each step is the exact
  rotation of the trapezoidal rate increment plus the coning term (w_{j-1} x w_j) dt^2 / 12.
* **Measurement** (seed paper eq. 3, generalized form) Z_f = L~ (S_f f' + b_f) + g_n, g_n = (0, 0, -g): the
  calibrated specific force against gravity, zero for the true calibration and attitude. Linearised with
  errors delta = true - estimate and L~ = exp([beta x]) L (algorithms.md 4.2):

      Z_f ~ [g_n x] beta - L (dS_f f' + db_f) + L [w x]^2 dr + v,      d beta / dt = -L (dS_w w' + db_w) + L n_w.

* **State**: beta (3), S_f in the requested gauge (6: symmetric or upper-triangular entries), b_f (3), S_w (9),
  b_w (3) [, lever arm r (3)]; parameters are constants. After every update the estimated errors are folded
  into L~ and the parameters (feedback form).
* **Restart** at every mounting: static alignment of the tilt on the first second of its first stop, with the
  alignment error's cross-covariance with the parameters (algorithms.md 4.2): beta = K_h L H_f dtheta + noise,
  P_bt = K_h L H_f P_tt, P_bb = K_h L H_f P_tt H_f^T L^T K_h^T + P_align. Parameters and their covariance are
  kept. The azimuth is arbitrary when the Earth rate is neglected (as in the paper); when the site models
  it, the azimuth is the one that puts the spin axis on the site's shaft azimuth and the Earth rate is taken
  out of the corrected rate. Either way the azimuth error is an unobservable sink.

Three things make the textbook filter work on this bench (each was found necessary; see README_ekf.md):

1. **First-estimate Jacobians on fixed references** (:class:`_Reference`). Jacobians evaluated on raw samples
   regress noise on noise (errors in variables: S_f and S_w are pulled towards zero); evaluated on the running
   estimate they make unobservable directions look observable, so the filter grows over-confident and
   diverges at the next mounting (the EKF inconsistency known from SLAM). Per mounting the Jacobians use a
   noise-free fit of the raw specific force in the table-angle domain, the rate along the shaft, and the
   alignment attitude turned by the table angle.
2. **Annealed passes.** The first pass assumes ``anneal`` times the sensor noise (at least ANNEAL_MIN_*): with
   moderate gains the linearisation errors of a nominal start cannot throw it out of the linear zone. The last
   pass starts again from the prior covariance, about the previous pass's estimate, with the real noise; its
   estimate and covariance are the result, so no data are counted twice (algorithms.md 4.3 "repeated passes").
   That last pass is *linearised* about the previous estimate (LINEARISED_FINAL_PASS): the parameters in the
   propagation and in Z_f stay at the linearisation point, the attitude follows a nominal trajectory kept near
   the truth by an attitude-only tracker, and the estimated errors accumulate in the error mean without
   feedback. A feedback filter restarted from the wide prior moves its estimate by O(prior) along directions
   that are only weakly observed for a while (tilt against accelerometer bias and scale during the first
   ramp of mounting 1: 0.5 m/s^2 and 0.05 rad within 0.3 s, measured) and the second-order terms of such a
   move (g beta^2 / 2 ~ 1e-2 m/s^2) broke its consistency (NIS 40 per degree of freedom at the ramp, a
   9-sigma scale error on seed 1004 at T = 160 s, divergence with a quiet accelerometer). Linearised, the
   wander stays in the linear error mean, and the model is nonlinear only in the true error of the
   linearisation point (about 1e-5), whose second-order terms are far below the noise.
3. **Block measurements.** The covariance is updated on the mean of the per-sample Z_f over short blocks
   (0.1 s while the table moves, 0.5 s at rest) while the attitude is propagated at the full rate. The block
   model is exact to first order: its Jacobian is the block mean of the per-sample ones (including the drift
   that the gyro errors cause inside the block), its noise the averaged accelerometer noise plus the averaged
   attitude random walk, whose correlation with the block's process noise is carried in the update (the joint
   Gaussian of the block-end state and the block measurement). Only the variation of the Jacobian inside a
   block is lost; it carries the signal at w and 2w, a fraction of about (k w T_b)^2 / 12 of it for harmonic
   k: 0.5 % at 2 rad/s and T_b = 0.1 s.

The recursion is compiled with numba (plain Python without it, ~100x slower): its cost is the overhead of
tiny 3x3 and 24x24 operations, which numpy cannot vectorise across the sequential blocks.

**Consistency and divergence.** The normalised innovation squared (NIS; chi^2 with 3 degrees of freedom per
block for a consistent filter) is reported per mounting in ``extra``. Innovations beyond the linear zone, NIS
far above its expectation over a window, or absurd parameters raise :class:`SolverDiverged`, never a result.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from benchctl.calib.experiment import as_experiment, earth_rate_nav, shaft_nav
from benchctl.calib.model import Calibration

# ----------------------------------------------------------------------------------------------- constants
ALIGN_S = 1.0  # s of the first stop used by the static alignment
BLOCK_MOVING_S = 0.1  # s per measurement block while the table may move (ramps, spins)
BLOCK_STOP_S = 0.5  # s per measurement block inside a stop segment
SIGMA_FLOOR_F = 1e-4  # m/s^2 per sample: least noise assumed (noise-free simulations: the model error; P conditioning)
SIGMA_FLOOR_W = 1e-5  # rad/s per sample
ANNEAL_MIN_F = 0.03  # m/s^2 per sample: least noise assumed by the first of several passes
ANNEAL_MIN_W = 0.03  # rad/s per sample
ANNEAL_RETRY = 10.0  # factor on the first pass's noise when that pass diverged
ANNEAL_RETRIES = 1
CHI2_3DOF_99 = 11.345  # 99 % point of chi^2 with 3 degrees of freedom
LINEARISED_FINAL_PASS = True  # see solve_ekf
RELINEARISE_SIGMA = 1.0  # the linearised last pass is repeated while it moves a parameter by more sigma ...
RELINEARISE_MAX = 3  # ... at most this many runs in all
LEVER_RAMP_UPDATES = True
ACCEL_CORNER_FRACTION = 0.2  # see _corner_blocks
ACCEL_HALF_WINDOW_S = 0.05  # s, half window of the averaged table rate differentiated for the tangential term
REST_HALF_WINDOW_S = 0.05  # s, half window of the averaged rate that tells rest outside the segments
REST_SIGMAS = 6.0  # ... at rest while within this many sigma of zero (Gaussian false 'moving': 2e-9 per sample)


@dataclass(frozen=True)
class Prior:
    """1-sigma of the initial parameter errors around the starting point (a datasheet-level MEMS prior).

    matrix: entries of S_f and S_w (scale factors and misalignments, dimensionless); accel_bias m/s^2;
    gyro_bias rad/s; lever_arm m; g_sensitivity (rad/s)/(m/s^2).
    """

    matrix: float = 0.05
    accel_bias_m_s2: float = 0.5
    gyro_bias_rad_s: float = 0.05
    lever_arm_m: float = 0.1
    g_sensitivity: float = 2e-3  # (rad/s)/(m/s^2) per entry of G: about 1 deg/s per g, ten times a consumer part


@dataclass(frozen=True)
class Limits:
    """Divergence tests. innovation_rad: largest tolerated block innovation in units of g (the attitude error
    at which the linearisation fails); nis_window_s / nis_limit: the NIS per degree of freedom averaged over a
    window of this length must stay below the limit; matrix / accel_bias / gyro_bias: physically sane
    parameters (|S - I| entries, |b| in m/s^2 and rad/s)."""

    innovation_rad: float = 0.2
    nis_window_s: float = 10.0
    nis_limit: float = 25.0
    matrix: float = 0.5
    accel_bias_m_s2: float = 5.0
    gyro_bias_rad_s: float = 0.5


class SolverDiverged(RuntimeError):
    """The filter left its linear zone or became inconsistent; the message says where and what to try."""


# ----------------------------------------------------------------------------------------------- helpers
def _rotations(phi: np.ndarray) -> np.ndarray:
    """exp([phi x]) for rotation vectors phi (M,3): Rodrigues, R = cos a I + sinc a [phi x] + b phi phi^T."""
    a2 = np.einsum("ij,ij->i", phi, phi)
    a = np.sqrt(a2)
    small = a < 1e-4
    with np.errstate(invalid="ignore", divide="ignore"):
        sinc = np.where(small, 1.0 - a2 / 6.0 + a2 * a2 / 120.0, np.sin(a) / np.where(small, 1.0, a))
        b = np.where(small, 0.5 - a2 / 24.0 + a2 * a2 / 720.0, (1.0 - np.cos(a)) / np.where(small, 1.0, a2))
    R = b[:, None, None] * phi[:, :, None] * phi[:, None, :]
    c = np.cos(a)
    R[:, 0, 0] += c
    R[:, 1, 1] += c
    R[:, 2, 2] += c
    sp = sinc[:, None] * phi
    R[:, 0, 1] -= sp[:, 2]
    R[:, 1, 0] += sp[:, 2]
    R[:, 0, 2] += sp[:, 1]
    R[:, 2, 0] -= sp[:, 1]
    R[:, 1, 2] -= sp[:, 0]
    R[:, 2, 1] += sp[:, 0]
    return R


def _rotation(phi: np.ndarray) -> np.ndarray:
    return _rotations(phi[None, :])[0]


def _align(f_body: np.ndarray) -> np.ndarray:
    """Attitude L (z -> n) that puts the body vector f_body (measured specific force at rest) on the up axis;
    the azimuth is the one of the smallest such rotation."""
    u = f_body / np.linalg.norm(f_body)
    up = np.array([0.0, 0.0, 1.0])
    axis = np.cross(u, up)
    s, c = np.linalg.norm(axis), float(u @ up)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return _rotation(axis / s * np.arctan2(s, c))


def gauge_basis(gauge: str) -> np.ndarray:
    """D (9x6): vec_row(S_f) = D p for the 6 free entries p = (S11, S22, S33, S12, S13, S23) of the gauge."""
    D = np.zeros((9, 6))
    for k, (i, j) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
        D[3 * i + j, k] = 1.0
        if gauge == "symmetric":
            D[3 * j + i, k] = 1.0
        elif gauge != "upper-triangular":
            raise ValueError(f"gauge must be 'symmetric' or 'upper-triangular', got {gauge!r}")
    return D


def estimate_noise(recording) -> tuple[float, float]:
    """White-noise 1-sigma per sample (accelerometer m/s^2, gyro rad/s) from the stop segments: the RMS over
    the three axes of std(first difference) / sqrt(2), which ignores a slow drift of the mean."""
    recording = as_experiment(recording)
    df, dw = [], []
    for seg in recording.segments:
        if seg.kind != "stop":
            continue
        sl = recording.segment_samples(seg)
        if sl.stop - sl.start >= 3:
            df.append(np.diff(recording.accel[sl], axis=0))
            dw.append(np.diff(recording.gyro[sl], axis=0))
    if not df:
        raise ValueError("the recording has no stop segment to estimate the sensor noise from; "
                         "pass noise=(sigma_f m/s^2, sigma_w rad/s)")
    sf = float(np.sqrt(np.mean(np.concatenate(df) ** 2) / 2.0))
    sw = float(np.sqrt(np.mean(np.concatenate(dw) ** 2) / 2.0))
    return max(sf, SIGMA_FLOOR_F), max(sw, SIGMA_FLOOR_W)


# ----------------------------------------------------------------------------------------------- kernel
# The block recursion is compiled with numba when it is installed (about 30x faster than numpy on 3x3
# and 24x24 operations, whose cost is call overhead); without numba the same code runs as plain Python.
try:
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba is missing
    def njit(*args, **kwargs):
        return (lambda f: f) if not args or not callable(args[0]) else args[0]


@njit(cache=True)
def _rodrigues(p0, p1, p2, out):
    """exp([p x]) into out (3x3)."""
    a2 = p0 * p0 + p1 * p1 + p2 * p2
    if a2 < 1e-8:
        s = 1.0 - a2 / 6.0 + a2 * a2 / 120.0
        b = 0.5 - a2 / 24.0 + a2 * a2 / 720.0
        c = 1.0 - a2 / 2.0 + a2 * a2 / 24.0
    else:
        a = np.sqrt(a2)
        s = np.sin(a) / a
        b = (1.0 - np.cos(a)) / a2
        c = np.cos(a)
    out[0, 0] = c + b * p0 * p0
    out[1, 1] = c + b * p1 * p1
    out[2, 2] = c + b * p2 * p2
    out[0, 1] = b * p0 * p1 - s * p2
    out[1, 0] = b * p0 * p1 + s * p2
    out[0, 2] = b * p0 * p2 + s * p1
    out[2, 0] = b * p0 * p2 - s * p1
    out[1, 2] = b * p1 * p2 - s * p0
    out[2, 1] = b * p1 * p2 + s * p0


@njit(cache=True)
def _linearise_block(k, e, t, f_raw, w_raw, f_reg, w_reg, L_ref, w_ref, a_ref, S_f, b_f, S_w, b_w, G, r, L, D,
                     lever, i_lev, gsens, g, sigma_w, omega_n, stop, H, Phi_end, L_end, z_out):
    """Propagate the attitude L from sample k through e (Poisson's equation with the corrected rate: exact
    rotation of the trapezoidal rate increment plus coning) and linearise the block-mean measurement
    Z_f = L~ (S_f f' + b_f) + g_n about the estimate, with the Jacobians on the mounting's fixed references.

    The corrected rate is w~ = S_w w' + b_w [+ G f~] (gsens: the g-sensitivity acting on the calibrated specific
    force f~ = S_f f' + b_f of the same sample), so that d beta / dt = -L (dS_w w' + db_w + dG f) + L n_w; the
    Jacobian of dG uses the calibrated accelerometer reference S_f f_reg + b_f.
    The Jacobians are evaluated at the reference attitude L_ref (see :class:`_Reference`). omega_n: the Earth
    rate in the level frame (rad/s, zeros when neglected), taken out of the corrected rate in body axes with the
    running attitude (the level frame turns with the Earth).
    stop: the block lies in a stop segment, where the table is at rest: the attitude is held (no propagation,
    no attitude random walk) and the gyro's block mean is a second measurement, Z_w = mean(w~) - L~^T omega_n
    ~ -(dS_w w' + db_w + dG f) + v_w (a zero-rate update; rows 3-5 of H): the gyro samples of a stop then tell
    the gyro bias directly, its vertical part too, which the tilt alone cannot (the azimuth is a sink), as the
    stops' gyro means do in the FFT and ML solvers.
    Fills H (6,n) w.r.t. the state at sample k (rows 3-5 only at a stop), Phi_end (3, 12 [+ 9]) (beta at e from
    the gyro errors S_w, b_w [, G]), L_end and z_out (6: the innovations, the accelerometer's in the reference
    level frame); i_lev: index of the lever arm in the state. Returns (Q_end, s_cross, s_mean, azimuth): the
    attitude random walk's variance over the block, its covariance with the block mean and the block mean's own
    variance (rad^2 per axis), and the running attitude's azimuth relative to the reference.
    """
    M = e - k
    # azimuth of the running attitude relative to the reference (see _Filter.block)
    e10 = 0.0
    e01 = 0.0
    e00 = 0.0
    e11 = 0.0
    for c in range(3):
        e10 += L[1, c] * L_ref[k, 0, c]
        e01 += L[0, c] * L_ref[k, 1, c]
        e00 += L[0, c] * L_ref[k, 0, c]
        e11 += L[1, c] * L_ref[k, 1, c]
    az = np.arctan2(e10 - e01, e00 + e11)

    z = np.zeros(3)
    F4 = np.zeros((3, 3, 4))
    G0 = np.zeros((3, 3, 7))  # columns: w' (3), 1 (bias), f (3, g-sensitivity)
    G1 = np.zeros((3, 3, 7))
    A = np.zeros((3, 3))
    R = np.empty((3, 3))
    Lc = L.copy()
    Lt = np.empty((3, 3))
    Lj = np.empty((3, 3))  # attitude of the Jacobians at sample i
    Lmid = np.empty((3, 3))  # ... and between samples i-1 and i
    wp = np.empty(3)
    wc = np.empty(3)
    fc = np.empty(3)
    fp_reg = np.zeros(3)  # calibrated accelerometer reference at sample i-1 (g-sensitivity Jacobian)
    fc_reg = np.zeros(3)
    zw = np.zeros(3)  # at a stop: sums of the corrected rate, of the gyro and accelerometer references
    wr_sum = np.zeros(3)
    fr_sum = np.zeros(3)
    for a in range(3):
        fc[a] = b_f[a] + S_f[a, 0] * f_raw[k, 0] + S_f[a, 1] * f_raw[k, 1] + S_f[a, 2] * f_raw[k, 2]
        fp_reg[a] = b_f[a] + S_f[a, 0] * f_reg[k, 0] + S_f[a, 1] * f_reg[k, 1] + S_f[a, 2] * f_reg[k, 2]
    for a in range(3):
        wp[a] = (b_w[a] + S_w[a, 0] * w_raw[k, 0] + S_w[a, 1] * w_raw[k, 1] + S_w[a, 2] * w_raw[k, 2]
                 - L[0, a] * omega_n[0] - L[1, a] * omega_n[1] - L[2, a] * omega_n[2])
        if gsens:
            wp[a] += G[a, 0] * fc[0] + G[a, 1] * fc[1] + G[a, 2] * fc[2]
    q_end = 0.0
    s_cross = 0.0
    s_mean = 0.0
    for j in range(1, M + 1):
        i = k + j
        dt = t[i] - t[i - 1]
        for a in range(3):
            fc[a] = b_f[a] + S_f[a, 0] * f_raw[i, 0] + S_f[a, 1] * f_raw[i, 1] + S_f[a, 2] * f_raw[i, 2]
        for a in range(3):
            wc[a] = (b_w[a] + S_w[a, 0] * w_raw[i, 0] + S_w[a, 1] * w_raw[i, 1] + S_w[a, 2] * w_raw[i, 2]
                     - Lc[0, a] * omega_n[0] - Lc[1, a] * omega_n[1] - Lc[2, a] * omega_n[2])
            if gsens:
                wc[a] += G[a, 0] * fc[0] + G[a, 1] * fc[1] + G[a, 2] * fc[2]
        if not stop:
            h = dt * dt / 12.0
            p0 = 0.5 * (wp[0] + wc[0]) * dt + (wp[1] * wc[2] - wp[2] * wc[1]) * h
            p1 = 0.5 * (wp[1] + wc[1]) * dt + (wp[2] * wc[0] - wp[0] * wc[2]) * h
            p2 = 0.5 * (wp[2] + wc[2]) * dt + (wp[0] * wc[1] - wp[1] * wc[0]) * h
            _rodrigues(p0, p1, p2, R)
            for a in range(3):
                for b in range(3):
                    Lt[a, b] = Lc[a, 0] * R[0, b] + Lc[a, 1] * R[1, b] + Lc[a, 2] * R[2, b]
            Lc[:, :] = Lt
        for a in range(3):
            for b in range(3):
                Lj[a, b] = L_ref[i, a, b]
                Lmid[a, b] = 0.5 * (L_ref[i - 1, a, b] + L_ref[i, a, b])
        if lever:  # remove the lever-arm terms of the current estimate: f - [w x]^2 r - [w_dot x] r
            wr_dot = wc[0] * r[0] + wc[1] * r[1] + wc[2] * r[2]
            w2 = wc[0] * wc[0] + wc[1] * wc[1] + wc[2] * wc[2]
            for a in range(3):
                fc[a] -= wc[a] * wr_dot - w2 * r[a]
            # tangential: the reference table acceleration (the gyros' derivative is too noisy)
            fc[0] -= a_ref[i, 1] * r[2] - a_ref[i, 2] * r[1]
            fc[1] -= a_ref[i, 2] * r[0] - a_ref[i, 0] * r[2]
            fc[2] -= a_ref[i, 0] * r[1] - a_ref[i, 1] * r[0]
        for a in range(3):
            z[a] += Lc[a, 0] * fc[0] + Lc[a, 1] * fc[1] + Lc[a, 2] * fc[2]
        if gsens:
            for a in range(3):
                fc_reg[a] = b_f[a] + S_f[a, 0] * f_reg[i, 0] + S_f[a, 1] * f_reg[i, 1] + S_f[a, 2] * f_reg[i, 2]
        if stop:
            for a in range(3):
                zw[a] += wc[a]
                wr_sum[a] += w_reg[i, a]
                fr_sum[a] += fc_reg[a]
        # Jacobians on the references
        ci = (M - j + 1) / M  # weight of this increment in the block mean of beta
        for nn in range(3):
            for a in range(3):
                lr = Lj[nn, a]
                for c in range(3):
                    F4[nn, a, c] += lr * f_reg[i, c]
                F4[nn, a, 3] += lr
                if stop:
                    continue
                lg = Lmid[nn, a] * dt
                for c in range(3):
                    v = lg * 0.5 * (w_reg[i - 1, c] + w_reg[i, c])
                    G0[nn, a, c] += v
                    G1[nn, a, c] += ci * v
                G0[nn, a, 3] += lg
                G1[nn, a, 3] += ci * lg
                if gsens:
                    for c in range(3):
                        v = lg * 0.5 * (fp_reg[c] + fc_reg[c])
                        G0[nn, a, 4 + c] += v
                        G1[nn, a, 4 + c] += ci * v
        if lever:
            w2 = w_ref[i, 0] ** 2 + w_ref[i, 1] ** 2 + w_ref[i, 2] ** 2
            for nn in range(3):
                lw = Lj[nn, 0] * w_ref[i, 0] + Lj[nn, 1] * w_ref[i, 1] + Lj[nn, 2] * w_ref[i, 2]
                for b in range(3):
                    A[nn, b] += lw * w_ref[i, b] - w2 * Lj[nn, b]
                # + L [a x]: column b of [a x] is a x e_b
                A[nn, 0] += Lj[nn, 1] * a_ref[i, 2] - Lj[nn, 2] * a_ref[i, 1]
                A[nn, 1] += Lj[nn, 2] * a_ref[i, 0] - Lj[nn, 0] * a_ref[i, 2]
                A[nn, 2] += Lj[nn, 0] * a_ref[i, 1] - Lj[nn, 1] * a_ref[i, 0]
        q = 0.0 if stop else (sigma_w * dt) ** 2
        q_end += q
        s_cross += q * ci
        s_mean += q * ci * ci
        wp[:] = wc
        fp_reg[:] = fc_reg
    L_end[:, :] = Lc
    ca = np.cos(az)
    sa = np.sin(az)
    z0 = z[0] / M
    z1 = z[1] / M
    z2 = z[2] / M - g
    # innovation back into the reference level frame (rotation by -az about the vertical)
    z_out[0] = ca * z0 + sa * z1
    z_out[1] = -sa * z0 + ca * z1
    z_out[2] = z2

    n = H.shape[1]
    for a in range(6):
        z_out[a] = z_out[a] if a < 3 else zw[a - 3] / M
        for b in range(n):
            H[a, b] = 0.0
    if stop:  # the zero-rate rows
        for a in range(3):
            for c in range(3):
                H[3 + a, 12 + 3 * a + c] = -wr_sum[c] / M
                if gsens:
                    H[3 + a, 24 + 3 * a + c] = -fr_sum[c] / M
            H[3 + a, 21 + a] = -1.0
    H[0, 1] = g  # [g_n x], g_n = (0, 0, -g)
    H[1, 0] = -g
    for nn in range(3):
        for p in range(6):
            acc = 0.0
            for a in range(3):
                for c in range(3):
                    acc += F4[nn, a, c] * D[3 * a + c, p]
            H[nn, 3 + p] = -acc / M
        for a in range(3):
            H[nn, 9 + a] = -F4[nn, a, 3] / M
        for a in range(3):
            for c in range(3):
                Phi_end[nn, 3 * a + c] = -G0[nn, a, c]
                if gsens:
                    Phi_end[nn, 12 + 3 * a + c] = -G0[nn, a, 4 + c]
            Phi_end[nn, 9 + a] = -G0[nn, a, 3]
    # H_beta @ Phi_mean: row 0 = g * Phi_mean[1], row 1 = -g * Phi_mean[0]
    for a in range(3):
        for c in range(3):
            H[0, 12 + 3 * a + c] = -g * G1[1, a, c]
            H[1, 12 + 3 * a + c] = g * G1[0, a, c]
            if gsens:
                H[0, 24 + 3 * a + c] = -g * G1[1, a, 4 + c]
                H[1, 24 + 3 * a + c] = g * G1[0, a, 4 + c]
        H[0, 21 + a] = -g * G1[1, a, 3]
        H[1, 21 + a] = g * G1[0, a, 3]
    if lever:
        for nn in range(3):
            for b in range(3):
                H[nn, i_lev + b] = A[nn, b] / M
    return q_end, s_cross, s_mean, az


@njit(cache=True)
def _run_blocks(ends, update, stop_block, k_start, t, f_raw, w_raw, f_reg, w_reg, L_ref, w_ref, a_ref, S_f, b_f, S_w, b_w, G,
                r, L, P, D, lever, i_lev, gsens, g, sigma_f, sigma_w, innovation_limit, m0, nis_out, znorm_out,
                linear, track_var, omega_n, hist_m, hist_var, i_acc, q_bias, mean_weight, acc):
    """The filter over one mounting's blocks (end indices ``ends``, from sample k_start); updates the state
    (S_f, b_f, S_w, b_w, G, r, L, P) in place. m0: the error state's mean at the start (zero, except when the
    mounting is re-run about a new linearisation point). Returns (status, block): status 0 = done,
    1 = non-finite state, 2 = innovation beyond ``innovation_limit`` (m/s^2) at that block.

    State: beta (3), S_f (6), b_f (3), S_w (9), b_w (3) [, G (9) when gsens][, r (3) at i_lev when lever]
    [, a_f, a_w (6) at i_acc >= 0: the running mean bias].

    Bias random walk (i_acc >= 0; algorithms.md 4.2 "random walks for bias instability"): b_f and b_w are the
    biases at the current sample, each channel a Wiener process of intensity q_bias[0] (accelerometer,
    m/s^2/sqrt(s)) or q_bias[1] (gyro, rad/s/sqrt(s)); a = sum_j mean_weight[j] b_j accumulates the run's mean
    bias over the samples passed (mean_weight: 1 / the steady samples of the run on the segments' samples, 0
    elsewhere), the reported bias. Over a block (samples k+1..e) the bias moves by increments e_i of variance
    q^2 dt_i, and a gains c b_k + sum_i W_i e_i with c = sum_j mean_weight[j], W_i = sum_{j>=i} mean_weight[j]:
    the process noise of (b, a) is q^2 [[sum dt, sum dt W], [sum dt W, sum dt W^2]] per channel. The walk inside
    one block (0.1-0.5 s) is neglected in the block's measurement. acc: the estimate of a (6), in/out.

    linear: the linearised filter of the final pass (see :func:`solve_ekf`): the parameters stay at their
    starting values (the linearisation point) and the estimated errors accumulate in the mean m, returned in
    m0; the attitude L is the nominal trajectory, kept near the truth by an attitude-only tracker (a scalar
    Kalman filter per horizontal axis with the parameters fixed, variance track_var[0] rad^2 in/out) whose
    corrections c move the linearisation point, so that m_beta loses c. Nothing the filter estimates feeds
    back into the nonlinear propagation: its wander along weakly observed directions (tilt against bias at the
    first ramp of a mounting, O(prior) before the spin resolves it) stays linear.

    hist_m, hist_var: (blocks, n) arrays that receive the error mean and the covariance's diagonal after each
    block (the estimate history, :class:`EstimateHistory`), or (0, n) arrays for none."""
    n = P.shape[0]
    ng = 21 if gsens else 12  # gyro error states driving beta: S_w, b_w [, G], from index 12
    drift = i_acc >= 0
    H6 = np.zeros((6, n))
    z6 = np.zeros(6)
    Phi = np.zeros((3, ng))
    L_end = np.empty((3, 3))
    Rfb = np.empty((3, 3))
    m = m0.copy()  # error-state mean (zero after the first feedback)
    k = k_start
    for bi in range(len(ends)):
        e = ends[bi]
        stop = stop_block[bi]
        q_end, s_cross, s_mean, az = _linearise_block(
            k, e, t, f_raw, w_raw, f_reg, w_reg, L_ref, w_ref, a_ref, S_f, b_f, S_w, b_w, G, r, L, D, lever,
            i_lev, gsens, g, sigma_w, omega_n, stop, H6, Phi, L_end, z6)
        nz = 6 if stop else 3  # measurement rows: the accelerometer's [, the zero-rate gyro's at a stop]
        H = np.ascontiguousarray(H6[0:nz, :])
        z0, z1, z2 = z6[0], z6[1], z6[2]
        M = e - k
        c_mean = 0.0  # the bias walk over the block (docstring)
        s_dt = 0.0
        s_dtw = 0.0
        s_dtw2 = 0.0
        if drift:
            for i in range(e, k, -1):
                c_mean += mean_weight[i]
                dt = t[i] - t[i - 1]
                s_dt += dt
                s_dtw += dt * c_mean
                s_dtw2 += dt * c_mean * c_mean
        k = e
        z = z6[0:nz] - H @ m  # innovation against the mean
        znorm_out[bi] = np.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
        m_end = m.copy()
        m_end[0:3] += Phi @ m[12:12 + ng]
        PH = P @ np.ascontiguousarray(H.T)  # (n,3), the prior at the block start
        # prediction to the block end: the beta rows change (the gyro errors turn the attitude) and, with the
        # bias walk, the running mean a gains c b
        T = P[0:3, :] + Phi @ np.ascontiguousarray(P[12:12 + ng, :])
        if drift:
            for a in range(3):
                m_end[i_acc + a] += c_mean * m[9 + a]
                m_end[i_acc + 3 + a] += c_mean * m[21 + a]
                acc[a] += c_mean * b_f[a]
                acc[3 + a] += c_mean * b_w[a]
                for b in range(n):
                    P[i_acc + a, b] += c_mean * P[9 + a, b]
                    P[i_acc + 3 + a, b] += c_mean * P[21 + a, b]
        P[0:3, :] = T
        for a in range(3):  # columns: P F^T (rows already moved)
            for b in range(n):
                acc_c = P[b, a]
                for c in range(ng):
                    acc_c += P[b, 12 + c] * Phi[a, c]
                P[b, a] = acc_c
            if drift:
                for b in range(n):
                    P[b, i_acc + a] += c_mean * P[b, 9 + a]
                    P[b, i_acc + 3 + a] += c_mean * P[b, 21 + a]
        for a in range(3):
            P[a, a] += q_end
        if drift:
            for tr in range(2):
                qq = q_bias[tr] * q_bias[tr]
                for a in range(3):
                    ib = 9 + 12 * tr + a
                    ia = i_acc + 3 * tr + a
                    P[ib, ib] += qq * s_dt
                    P[ib, ia] += qq * s_dtw
                    P[ia, ib] += qq * s_dtw
                    P[ia, ia] += qq * s_dtw2
        rm = sigma_f * sigma_f / M
        c0 = 0.0
        c1 = 0.0
        if linear:  # the nominal attitude's own tracker: beta_1, beta_2 from z1 = -g beta_1, z0 = g beta_2
            pa = track_var[0]
            pz = g * g * (pa + s_mean) + rm
            if update[bi]:
                kg = g * (pa + s_cross) / pz
                c0 = -kg * z1
                c1 = kg * z0
                track_var[0] = pa + q_end - kg * g * (pa + s_cross)
            else:
                track_var[0] = pa + q_end
        if update[bi]:
            # joint Gaussian of (block-end state, block-mean measurement), conditioned on the measurement
            S = H @ PH
            S[0, 0] += rm + s_mean * g * g
            S[1, 1] += rm + s_mean * g * g
            S[2, 2] += rm
            for a in range(3, nz):
                S[a, a] += sigma_w * sigma_w / M
            cross = PH.copy()
            cross[0:3, :] += Phi @ np.ascontiguousarray(PH[12:12 + ng, :])
            if drift:
                for a in range(3):
                    for b in range(nz):
                        cross[i_acc + a, b] += c_mean * PH[9 + a, b]
                        cross[i_acc + 3 + a, b] += c_mean * PH[21 + a, b]
            cross[0, 1] -= s_cross * g  # + s_cross H_beta^T
            cross[1, 0] += s_cross * g
            Sinv = np.linalg.inv(S)
            K = cross @ Sinv
            dx = m_end + K @ z
            P -= K @ np.ascontiguousarray(cross.T)
            for a in range(n):
                for b in range(a + 1, n):
                    v = 0.5 * (P[a, b] + P[b, a])
                    P[a, b] = v
                    P[b, a] = v
            nis_out[bi] = (z @ (Sinv @ z)) * 3.0 / nz  # scaled to 3 degrees of freedom
            if not np.isfinite(nis_out[bi]):
                return 1, bi
        else:
            nis_out[bi] = np.nan
            dx = m_end
        if not np.all(np.isfinite(dx)):
            return 1, bi
        if hist_m.shape[0] > 0:
            for a in range(n):
                hist_m[bi, a] = dx[a]
                hist_var[bi, a] = P[a, a]
        if znorm_out[bi] > innovation_limit:
            return 2, bi
        # beta_3 (azimuth) is a sink: neither fed back nor kept (see _Filter.run)
        for a in range(n):
            P[2, a] = 0.0
            P[a, 2] = 0.0
        ca = np.cos(az)
        sa = np.sin(az)
        if linear:  # the nominal moves by the tracker's correction only; the estimate stays in m
            m[:] = dx
            m[0] -= c0
            m[1] -= c1
            m[2] = 0.0
            _rodrigues(-(ca * c0 - sa * c1), -(sa * c0 + ca * c1), 0.0, Rfb)
            L[:, :] = Rfb @ L_end
            continue
        m[:] = 0.0  # the feedback below folds the mean into the estimate
        # feedback, the attitude correction turned from the reference level frame into the running one
        _rodrigues(-(ca * dx[0] - sa * dx[1]), -(sa * dx[0] + ca * dx[1]), 0.0, Rfb)
        L[:, :] = Rfb @ L_end
        for p in range(9):
            acc_p = 0.0
            for q6 in range(6):
                acc_p += D[p, q6] * dx[3 + q6]
            S_f[p // 3, p % 3] += acc_p
        for a in range(3):
            b_f[a] += dx[9 + a]
            b_w[a] += dx[21 + a]
        for p in range(9):
            S_w[p // 3, p % 3] += dx[12 + p]
            if gsens:
                G[p // 3, p % 3] += dx[24 + p]
        if lever:
            for a in range(3):
                r[a] += dx[i_lev + a]
        if drift:
            for a in range(6):
                acc[a] += dx[i_acc + a]
    m0[:] = m
    return 0, len(ends)


# ----------------------------------------------------------------------------------------------- references
@dataclass
class _Reference:
    """The fixed references of one mounting, arrays over its samples (index 0 = the mounting's first sample).

    The Jacobians are evaluated on these (first-estimate Jacobians), never on the raw samples or on the
    running estimate:

    * raw samples as regressors: their noise is also in the innovation, and regressing one on the other pulls
      S_f and S_w towards zero along every direction the signal does not excite (errors in variables);
    * the running estimate (attitude, parameters): it moves with every update, so that directions which are
      unobservable (tilt against accelerometer bias at a stop, shaft tilt against the bias along the shaft in a
      spin) look observable after a few updates; the filter grows over-confident and diverges at the next
      mounting (the EKF inconsistency known from SLAM).

    f_reg: raw specific force, the angle-domain fit of :func:`_mounting_reference`; w_reg: raw rate, its part
    along the shaft only; L_ref: the attitude of the alignment turned about the shaft axis by the table angle
    kappa psi; w_ref: the calibrated table rate along that axis (lever-arm term). L_ref and w_ref depend on the
    estimate at the mounting's start and are set by :meth:`attach`; a mounting is therefore filtered twice, the
    second time about the first run's result (:func:`_filter_pass`).
    """

    f_reg: np.ndarray
    w_reg: np.ndarray
    steady: np.ndarray
    axis_raw: np.ndarray | None  # shaft axis in raw gyro coordinates (None: the mounting does not turn)
    psi: np.ndarray  # table angle (rad), kappa-scaled
    rate: np.ndarray  # table rate (rad/s), kappa-scaled
    accel: np.ndarray  # table acceleration (rad/s^2): derivative of the rate averaged over +-ACCEL_HALF_WINDOW_S
    fit_rms: float
    kappa: float
    L_ref: np.ndarray | None = None
    w_ref: np.ndarray | None = None
    a_ref: np.ndarray | None = None
    shaft_sign: float = 1.0  # sign of the spins' commanded rate: axis_raw * shaft_sign is the shaft's s1

    def attach(self, L0: np.ndarray, k0: int, S_w: np.ndarray) -> None:
        """References for the alignment L0 at sample k0 and the gyro calibration S_w (for the axis)."""
        n = len(self.psi)
        if self.axis_raw is None:
            self.L_ref = np.ascontiguousarray(np.broadcast_to(L0, (n, 3, 3)))
            self.w_ref = np.zeros((n, 3))
            self.a_ref = np.zeros((n, 3))
            return
        u = S_w @ self.axis_raw
        u /= np.linalg.norm(u)
        self.L_ref = np.ascontiguousarray(L0[None] @ _rotations(np.outer(self.psi - self.psi[k0], u)))
        self.w_ref = np.ascontiguousarray(self.rate[:, None] * u)
        self.a_ref = np.ascontiguousarray(self.accel[:, None] * u)


def _moving_average(x: np.ndarray, h: int) -> np.ndarray:
    """Centred moving average of +-h samples (shorter at the ends), (N,k)."""
    n = len(x)
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    i = np.arange(n)
    lo, hi = np.clip(i - h, 0, n), np.clip(i + h + 1, 0, n)
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def _gyro_regressor(recording, sl: slice, half_window_s: float = 0.5):
    """Raw gyro rate (N,3) for the Jacobians of one mounting and the mask of its steady samples: the mean over
    each steady segment (the true rate is constant there), a moving average of +-half_window_s elsewhere
    (ramps, settling), so that the regressor's noise is not that of the block it is used in."""
    w = recording.gyro[sl]
    fs = 1.0 / np.median(np.diff(recording.t[sl]))
    reg = _moving_average(w, max(1, int(round(half_window_s * fs))))
    steady = np.zeros(len(w), bool)
    for seg in recording.segments:
        ss = recording.segment_samples(seg)
        lo, hi = max(ss.start, sl.start) - sl.start, min(ss.stop, sl.stop) - sl.start
        if hi > lo:
            reg[lo:hi] = w[lo:hi].mean(axis=0)
            steady[lo:hi] = True
    return reg, steady


def _still_outside_segments(rate: np.ndarray, stops: list[slice], segments: list[slice], fs: float) -> np.ndarray:
    """Mask of the samples outside every segment at which the table is at rest: the raw rate about the shaft
    (rad/s, rest removed), averaged over +-REST_HALF_WINDOW_S, is within REST_SIGMAS of that average's noise
    (the per-sample spread inside each stop, about the stop's own mean).

    The procedure runner closes a stop segment before it commands the ramp (0.9 s earlier on the simulated
    station) and opens segments only after measured settling, so a mounting holds rest outside its segments.
    There the raw rate is pure gyro noise: integrated into the reference table angle it turns the Jacobians
    by 1e-5 .. 1e-4 rad, which the filter takes as a measurement of the directions the stop left uncertain
    (tilt against accelerometer bias and scale, prior 0.5 m/s^2); the innovations hold no such signal, the
    large gains walk the estimate out of the linear zone and the filter diverged at the ramp onset. The table
    is still there, so its reference rate is zero, as in a stop. A gyro bias that drifts between stops by
    more than the threshold only makes such rest look like motion (the former behaviour).
    """
    n = len(rate)
    outside = np.ones(n, bool)
    for ss in segments:
        outside[ss] = False
    if not stops or not np.any(outside):
        return np.zeros(n, bool)
    within = np.concatenate([rate[ss] - rate[ss].mean() for ss in stops if ss.stop - ss.start > 1] or [[0.0]])
    sigma = float(np.sqrt(np.mean(within**2)))
    h = max(1, int(round(REST_HALF_WINDOW_S * fs)))
    smooth = _moving_average(rate[:, None], h)[:, 0]
    return outside & (np.abs(smooth) <= REST_SIGMAS * sigma / np.sqrt(2 * h + 1))


def _mounting_reference(recording, m, sl: slice, lever_arm: bool) -> _Reference:
    """The fixed regressors of mounting ``m`` (see :class:`_Reference`).

    The accelerometer regressor fits the whole continuous record to y = A + R cos(psi) + I sin(psi)
    [+ C rate^2] (algorithms.md 2.3, in the angle domain): while the IMU turns about the fixed shaft that is the
    exact form of the raw signal, so the fit is clean (noise averaged over the mounting) and fixed.
    psi = kappa * the integral of the raw rate about the shaft axis (minus its value at rest); kappa, the raw
    gyro scale about the shaft, starts from the spin rate of the accelerometer spectrum (fft.spin_rate) and is
    polished by Gauss-Newton on the angle-domain fit.
    """
    from benchctl.calib.fft import spin_rate

    recording = as_experiment(recording)
    t, f, w = recording.t[sl], recording.accel[sl], recording.gyro[sl]
    n = len(t)
    w_reg, steady = _gyro_regressor(recording, sl)
    segs = [s for s in recording.segments if s.mounting == m]
    local = [(s, recording.segment_samples(s)) for s in segs]
    local = [(s, slice(ss.start - sl.start, ss.stop - sl.start)) for s, ss in local]
    stops = [ss for s, ss in local if s.kind == "stop"]
    spins = [(s, ss) for s, ss in local if s.kind == "spin" and ss.stop - ss.start >= 10]
    rest = np.concatenate([w[ss] for ss in stops]).mean(axis=0) if stops else np.zeros(3)
    if not spins:
        fs = 1.0 / np.median(np.diff(t))
        reg = _moving_average(f, max(1, int(round(0.5 * fs))))
        for ss in stops:
            reg[ss] = f[ss].mean(axis=0)
        return _Reference(reg, w_reg, steady, None, np.zeros(n), np.zeros(n), np.zeros(n), float("nan"),
                          float("nan"))

    u = np.concatenate([w[ss] for _, ss in spins]).mean(axis=0) - rest
    u /= np.linalg.norm(u)
    # table rate and angle: the raw rate about the axis (it follows ramps and any rate wobble), zero in stops
    # and at rest outside them so that the reference is exactly constant there
    rate = (w - rest) @ u
    still = _still_outside_segments(rate, stops, [ss for _, ss in local], 1.0 / np.median(np.diff(t)))
    for ss in stops:
        rate[ss] = 0.0
    rate[still] = 0.0
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t))])
    # the true raw rate is rest + u * rate: the gyro regressor keeps only the along-shaft noise, where the
    # signal (the table rate) dwarfs it
    w_reg = rest + rate[:, None] * u
    kappas, weights = [], []
    for seg, ss in spins:
        i0, i1 = ss.start, ss.stop - 1
        raw_mean_rate = (psi[i1] - psi[i0]) / (t[i1] - t[i0])
        kappas.append(spin_rate(t[ss], f[ss], seg.rate) / abs(raw_mean_rate))
        weights.append(i1 - i0)
    kappa = float(np.average(kappas, weights=weights))
    fit = steady if lever_arm else np.ones(n, bool)
    extra_cols = [rate**2] if lever_arm else []
    psi_c = psi - psi[fit].mean()  # centred: the amplitudes and kappa decouple

    def design(k):
        return np.column_stack([np.ones(n), np.cos(k * psi_c), np.sin(k * psi_c), *extra_cols])

    for _ in range(8):  # Gauss-Newton on kappa with the linear amplitudes projected out
        G = design(kappa)[fit]
        coef, *_ = np.linalg.lstsq(G, f[fit], rcond=None)
        r = f[fit] - G @ coef
        d = psi_c[fit, None] * (-coef[1] * G[:, 2:3] + coef[2] * G[:, 1:2])
        d = d - G @ np.linalg.lstsq(G, d, rcond=None)[0]
        step = float(np.sum(d * r) / np.sum(d * d))
        kappa += float(np.clip(step, -1e-3, 1e-3))
        if abs(step) < 1e-14:
            break
    G = design(kappa)
    coef, *_ = np.linalg.lstsq(G[fit], f[fit], rcond=None)
    f_reg = G @ coef
    rms = float(np.sqrt(np.mean((f[fit] - f_reg[fit]) ** 2)))
    sign = float(np.sign(sum(float(seg.rate or 0.0) * (ss.stop - ss.start) for seg, ss in spins)) or 1.0)
    h = max(1, int(round(ACCEL_HALF_WINDOW_S / np.median(np.diff(t)))))
    accel = np.gradient(_moving_average(rate[:, None], h)[:, 0], t)  # ramps are piecewise linear in rate
    return _Reference(np.ascontiguousarray(f_reg), np.ascontiguousarray(w_reg), steady, u, kappa * psi,
                      kappa * rate, kappa * accel, rms, kappa, shaft_sign=sign)


# ----------------------------------------------------------------------------------------------- filter
class _Filter:
    """State, covariance and the block recursion; one instance per solve."""

    def __init__(self, S_f, b_f, S_w, b_w, r, gauge, lever_arm, g, sigma_f, sigma_w, prior: Prior,
                 omega_n=None, G=None, drift=None):
        """G: the g-sensitivity's start (None: G not estimated); drift: (q_f, q_w) random-walk intensities of
        the biases (m/s^2/sqrt(s), rad/s/sqrt(s)) or None (constant biases)."""
        self.S_f, self.b_f = np.array(S_f, float), np.array(b_f, float)
        self.S_w, self.b_w = np.array(S_w, float), np.array(b_w, float)
        self.r = np.array(r, float)
        self.gsens = G is not None
        self.G = np.array(G if G is not None else np.zeros((3, 3)), float)
        self.D = gauge_basis(gauge)
        self.lever = lever_arm
        # state layout (see _run_blocks): beta, S_f, b_f, S_w, b_w [, G] [, r] [, a_f, a_w]
        self.i_lev = 24 + (9 if self.gsens else 0)
        self.i_acc = self.i_lev + (3 if lever_arm else 0) if drift is not None else -1
        self.n = self.i_lev + (3 if lever_arm else 0) + (6 if drift is not None else 0)
        self.q_bias = np.array(drift if drift is not None else (0.0, 0.0), float)
        self.acc = np.zeros(6)  # estimate of the running mean bias (a_f, a_w) over the samples passed
        self.g = g
        self.K_h = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]) / g
        self.sigma_f, self.sigma_w = sigma_f, sigma_w
        p = np.zeros(self.n)
        p[3:9] = prior.matrix
        p[9:12] = prior.accel_bias_m_s2
        p[12:21] = prior.matrix
        p[21:24] = prior.gyro_bias_rad_s
        if self.gsens:
            p[24:33] = prior.g_sensitivity
        if lever_arm:
            p[self.i_lev:self.i_lev + 3] = prior.lever_arm_m
        self.P = np.diag(p**2)
        if self.drifting:  # a starts at zero, known: it is a sum over no samples yet
            self.P[self.i_acc:, :] = 0.0
            self.P[:, self.i_acc:] = 0.0
        self.L = np.eye(3)
        self.m = np.zeros(self.n)  # error-state mean of the linearised filter (truth - linearisation point)
        self.omega_n = np.zeros(3) if omega_n is None else np.asarray(omega_n, float)  # Earth rate, ENU rad/s

    # -- restart -----------------------------------------------------------------------------------------
    def align(self, accel_raw_window: np.ndarray, accel_regressor: np.ndarray,
              shaft: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Static alignment on a window of raw accelerometer samples at rest; resets beta with the
        cross-covariance of the alignment error with the accelerometer parameters (algorithms.md 4.2):
        beta = K_h L H_f theta + noise, H_f theta = dS_f f' + db_f, with f' the mounting's regressor over the
        window (the same the later Jacobians use, so that the tilt-bias combination stays unobservable).
        Returns A, the map beta = A theta (3 x parameters).

        shaft: (direction in body axes, direction in ENU) of the table shaft; when given, the azimuth is the
        one that puts the shaft's horizontal part on the site's (needed to model the Earth rate, whose
        azimuth error is left to the unobservable sink)."""
        fbar = accel_raw_window.mean(axis=0)
        self.L = _align(self.S_f @ fbar + self.b_f)
        if shaft is not None:
            have, want = self.L @ shaft[0], shaft[1]
            turn = np.arctan2(want[0], want[1]) - np.arctan2(have[0], have[1])  # azimuth, clockwise from North
            self.L = _rotation(np.array([0.0, 0.0, -turn])) @ self.L
        H = np.zeros((3, self.n - 3))  # (no columns on G, r or a: the alignment sees none of them)
        H[:, 0:6] = np.kron(np.eye(3), accel_regressor.mean(axis=0)[None, :]) @ self.D
        H[:, 6:9] = np.eye(3)
        A = self.K_h @ self.L @ H
        P = self.P
        Pt = P[3:, 3:]
        P[0:3, 3:] = A @ Pt
        P[3:, 0:3] = P[0:3, 3:].T
        align_var = self.sigma_f**2 / (self.g**2 * len(accel_raw_window))
        P[0:3, 0:3] = A @ Pt @ A.T + np.diag([align_var, align_var, 0.0])
        return A

    @property
    def drifting(self) -> bool:
        return self.i_acc >= 0

    # -- parameters as the (gauge-fixed) state vector -----------------------------------------------------
    def theta(self) -> np.ndarray:
        """The parameters in the state's order: S_f gauge entries (6), b_f, vec_row(S_w), b_w[, vec_row(G)][, r]
        [, a_f, a_w (the running mean bias)]."""
        p_f = self.S_f[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]
        parts = ([p_f, self.b_f, self.S_w.ravel(), self.b_w] + ([self.G.ravel()] if self.gsens else [])
                 + ([self.r] if self.lever else []) + ([self.acc] if self.drifting else []))
        return np.concatenate(parts)

    def set_theta(self, th: np.ndarray) -> None:
        self.S_f[:] = (self.D @ th[0:6]).reshape(3, 3)
        self.b_f[:] = th[6:9]
        self.S_w[:] = th[9:18].reshape(3, 3)
        self.b_w[:] = th[18:21]
        if self.gsens:
            self.G[:] = th[21:30].reshape(3, 3)
        if self.lever:
            self.r[:] = th[self.i_lev - 3:self.i_lev]
        if self.drifting:
            self.acc[:] = th[self.i_acc - 3:self.i_acc + 3]

    def _result_map(self) -> np.ndarray:
        """Rows of the state behind the result's parameters in theta's order, the running mean a in place of
        the current biases when the biases drift."""
        rows = np.arange(3, self.i_acc if self.drifting else self.n)
        if self.drifting:
            rows[6:9] = np.arange(self.i_acc, self.i_acc + 3)
            rows[18:21] = np.arange(self.i_acc + 3, self.i_acc + 6)
        return rows

    def result_theta(self) -> np.ndarray:
        """The result's parameters (theta without a; biases from a when they drift)."""
        th = self.theta()
        if not self.drifting:
            return th
        out = th[:self.i_acc - 3].copy()
        out[6:9], out[18:21] = self.acc[0:3], self.acc[3:6]
        return out

    def result_covariance(self) -> np.ndarray:
        rows = self._result_map()
        return self.P[np.ix_(rows, rows)]

    def file_covariance(self) -> np.ndarray:
        """Covariance of the file's parameter vector (model.py: S_f 9, b_f, S_w 9, b_w [, r] [, G])."""
        n_out = 24 + (3 if self.lever else 0) + (9 if self.gsens else 0)
        rows = self._result_map()
        T = np.zeros((n_out, len(rows)))
        T[0:9, 0:6] = self.D
        T[9:24, 6:21] = np.eye(15)
        if self.lever:
            T[24:27, self.i_lev - 3:self.i_lev] = np.eye(3)
        if self.gsens:
            T[n_out - 9:, 21:30] = np.eye(9)
        return T @ self.result_covariance() @ T.T

    def labels(self) -> list[str]:
        """Names of theta's entries (the estimate history)."""
        return parameter_labels(self.gsens, self.lever, self.drifting)

    def walk(self, duration_s: float, mean_weight: float) -> None:
        """The biases' random walk over ``duration_s`` outside the blocks (the remount gap), then the samples
        before the first block (the alignment window) into the running mean a with weight ``mean_weight``
        (their bias taken as the one at the window's end: the walk over 1 s is far below the run's)."""
        if not self.drifting:
            return
        P, ia = self.P, self.i_acc
        for tr, ib in enumerate((9, 21)):
            for c in range(3):
                P[ib + c, ib + c] += self.q_bias[tr] ** 2 * max(duration_s, 0.0)
        J = np.eye(self.n)
        J[ia:ia + 3, 9:12] = mean_weight * np.eye(3)
        J[ia + 3:ia + 6, 21:24] = mean_weight * np.eye(3)
        self.P = J @ P @ J.T
        self.m = J @ self.m
        self.acc += mean_weight * np.concatenate([self.b_f, self.b_w])

    # -- the recursion ---------------------------------------------------------------------------------------
    def run(self, t, f_raw, w_raw, ref: _Reference, ends: np.ndarray, update: np.ndarray, k_start: int,
            innovation_limit: float, m0: np.ndarray | None = None, linear: bool = False,
            keep_history: bool = False, mean_weight: np.ndarray | None = None, stop: np.ndarray | None = None):
        """Filter one mounting's blocks (mounting-local sample indices); returns (status, block, NIS per
        block, |innovation| per block), status as in :func:`_run_blocks`. keep_history (linear runs only): the
        estimate and its variance after every block go to ``self.last_history`` ((blocks, n) each).

        The errors live in the reference's level frame. The running attitude's azimuth may differ from the
        reference's by a large angle (it is unobservable: an uncorrected vertical gyro bias turns it freely at a
        stop), which no small-angle linearisation covers; instead the innovation is rotated back by that angle
        about the vertical (gravity and the isotropic noise do not change) and the attitude correction
        forward. The azimuth error beta_3 enters neither the measurement nor any other state's dynamics
        (the Earth rate's coupling Omega x beta is neglected): it is a sink, neither fed back (a large vertical part of one rotation vector
        would tilt the attitude) nor kept in the covariance.
        """
        nis = np.full(len(ends), np.nan)
        znorm = np.full(len(ends), np.nan)
        if linear:  # the error mean lives across mountings (set at the alignment); the tracker restarts here
            m0 = self.m
        track_var = np.array([0.5 * (self.P[0, 0] + self.P[1, 1])])
        rows = len(ends) if keep_history and linear else 0
        hist_m, hist_var = np.full((rows, self.n), np.nan), np.full((rows, self.n), np.nan)
        status, block = _run_blocks(
            np.asarray(ends, np.int64), np.asarray(update, np.bool_),
            np.zeros(len(ends), np.bool_) if stop is None else np.asarray(stop, np.bool_), int(k_start), t, f_raw, w_raw, ref.f_reg,
            ref.w_reg, ref.L_ref, ref.w_ref, ref.a_ref, self.S_f, self.b_f, self.S_w, self.b_w, self.G, self.r,
            self.L, self.P, self.D, self.lever, self.i_lev, self.gsens, self.g, self.sigma_f, self.sigma_w,
            innovation_limit, np.zeros(self.n) if m0 is None else m0, nis, znorm, bool(linear), track_var,
            self.omega_n, hist_m, hist_var, self.i_acc, self.q_bias,
            np.zeros(len(t)) if mean_weight is None else mean_weight, self.acc)
        if rows:  # linear: the estimate is the linearisation point plus the error mean
            self.last_history = (self.theta()[None, :] + hist_m[:, 3:], hist_var[:, 3:])
        return int(status), int(block), nis, znorm

    def estimate(self) -> "_Filter":
        """The linearised filter's estimate: linearisation point plus the error mean, folded (m = 0)."""
        self.set_theta(self.theta() + self.m[3:])
        self.m[:] = 0.0
        return self

    def renormalise(self) -> None:
        u, _, vt = np.linalg.svd(self.L)
        self.L = u @ vt


# ----------------------------------------------------------------------------------------------- history
@dataclass
class EstimateHistory:
    """The estimate of the result's pass after every block: what the filter knew at time t.

    ``t`` (s, recording clock), ``mounting`` per block; ``theta`` and ``sigma`` (blocks x parameters) in the
    state's order, named by :meth:`names` (S_f in the gauge's entries, b_f m/s^2, S_w, b_w rad/s [, r m]).
    Filled only by a linearised final pass (LINEARISED_FINAL_PASS), whose estimate is the linearisation point
    plus the error mean.
    """

    t: np.ndarray = None
    mounting: np.ndarray = None
    theta: np.ndarray = None
    sigma: np.ndarray = None
    gauge: str = "symmetric"
    labels: list | None = None

    def clear(self) -> None:
        self.t = self.mounting = self.theta = self.sigma = None

    def add(self, mounting: int, t: np.ndarray, theta: np.ndarray, var: np.ndarray) -> None:
        parts = {"t": np.asarray(t, float), "mounting": np.full(len(t), int(mounting)), "theta": theta,
                 "sigma": np.sqrt(np.clip(var, 0.0, None))}
        for key, value in parts.items():
            old = getattr(self, key)
            setattr(self, key, value if old is None else np.concatenate([old, value]))

    def names(self) -> list[str]:
        if self.labels:  # set by the filter (G, lever arm and the running mean bias in its layout)
            return list(self.labels)
        n = 0 if self.theta is None else self.theta.shape[1]
        return parameter_labels(lever=n > 21)


def parameter_labels(gsens: bool = False, lever: bool = False, drifting: bool = False) -> list[str]:
    """Names of the filter's parameter vector (theta) in its order: S_f's gauge entries, b_f, S_w, b_w [, G]
    [, r] [, the running mean biases]."""
    f = [f"S_f[{i}{j}]" for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))]
    names = (f + [f"b_f[{a}]" for a in "xyz"] + [f"S_w[{i}{j}]" for i in range(3) for j in range(3)]
             + [f"b_w[{a}]" for a in "xyz"])
    if gsens:
        names += [f"G[{i}{j}]" for i in range(3) for j in range(3)]
    if lever:
        names += [f"r[{a}]" for a in "xyz"]
    if drifting:
        names += [f"mean b_f[{a}]" for a in "xyz"] + [f"mean b_w[{a}]" for a in "xyz"]
    return names


# ----------------------------------------------------------------------------------------------- driver
def _blocks(t: np.ndarray, in_stop: np.ndarray, k0: int, k1: int, fs: float):
    """Block end indices from sample k0 (exclusive) to k1 (inclusive): BLOCK_STOP_S inside stops,
    BLOCK_MOVING_S elsewhere, never straddling a stop boundary."""
    m_stop = max(1, int(round(BLOCK_STOP_S * fs)))
    m_move = max(1, int(round(BLOCK_MOVING_S * fs)))
    change = np.flatnonzero(np.diff(in_stop[k0 + 1:k1 + 1].astype(np.int8))) + k0 + 1  # last index of a run
    ends = []
    k = k0
    ci = 0
    while k < k1:
        m = m_stop if in_stop[k + 1] else m_move
        e = min(k + m, k1)
        while ci < len(change) and change[ci] <= k:
            ci += 1
        if ci < len(change) and change[ci] < e:
            e = change[ci]
        ends.append(e)
        k = e
    return ends


def _corner_blocks(accel: np.ndarray, ends: np.ndarray, k0: int) -> np.ndarray:
    """Blocks (end indices ``ends`` from sample k0) over which the reference table acceleration (rad/s^2)
    changes by more than ACCEL_CORNER_FRACTION of its largest value: a ramp starts or ends inside them, and
    the averaged acceleration there is wrong by up to half the step (a tangential error of a r ~ 1e-2 m/s^2
    for 1 rad/s^2 and 2 cm, far above the noise), so they are only propagated."""
    peak = float(np.max(np.abs(accel))) if len(accel) else 0.0
    starts = np.concatenate([[k0], ends[:-1]])
    if peak == 0.0:
        return np.zeros(len(ends), bool)
    span = np.array([np.ptp(accel[a:b + 1]) for a, b in zip(starts, ends)])
    return span > ACCEL_CORNER_FRACTION * peak


@dataclass
class _Mounting:
    """What a pass needs of one mounting: its samples, alignment window, reference and blocks."""

    number: int
    sl: slice
    align: slice  # the alignment window (recording indices)
    ref: _Reference
    ends: np.ndarray  # block end indices, mounting-local
    update: np.ndarray  # per block: take the measurement (False: propagate only)
    stop: np.ndarray  # per block: inside a stop segment (attitude held, zero-rate update)


def _prepare(recording, lever_arm: bool) -> list[_Mounting]:
    """Per mounting: its samples, alignment window, fixed references and measurement blocks (``recording``:
    the experiment, ``experiment.as_experiment``)."""
    t = recording.t
    in_stop = np.zeros(len(t), bool)
    for seg in recording.segments:
        if seg.kind == "stop":
            in_stop[recording.segment_samples(seg)] = True
    fs = float(getattr(recording, "sample_rate_hz", 0.0) or 1.0 / np.median(np.diff(t)))
    n_align = max(2, int(round(ALIGN_S * fs)))
    out = []
    for m in recording.mountings:
        segs = [s for s in recording.segments if s.mounting == m]
        first = min(segs, key=lambda s: s.start)
        if first.kind != "stop":
            raise ValueError(f"{recording.path}: mounting {m} starts with a {first.kind} at t = {first.start} s; "
                             "the EKF needs a stop first for the static alignment")
        sl = recording.mounting_samples(m)
        stop_sl = recording.segment_samples(first)
        k_align_end = min(stop_sl.start + n_align, stop_sl.stop) - 1
        if k_align_end >= sl.stop - 1:
            raise ValueError(f"{recording.path}: mounting {m} has no samples after its alignment window")
        ref = _mounting_reference(recording, m, sl, lever_arm)
        ends = np.asarray(_blocks(t, in_stop, k_align_end, sl.stop - 1, fs)) - sl.start
        # with the lever arm modelled, the ramps' tangential term [w_dot x] r uses the reference table
        # acceleration (LEVER_RAMP_UPDATES False: ramps are only propagated, as before)
        update = np.ones(len(ends), bool)
        if lever_arm and not LEVER_RAMP_UPDATES:
            update = ref.steady[ends]
        elif lever_arm:  # ... except the blocks at a ramp's corners, where the averaged acceleration is smeared
            update = ~_corner_blocks(ref.accel, ends, k_align_end - sl.start)
        starts = np.concatenate([[k_align_end - sl.start], ends[:-1]])
        out.append(_Mounting(m, sl, slice(stop_sl.start, k_align_end + 1), ref, ends, update,
                             in_stop[sl][starts + 1] & in_stop[sl][ends]))
    return out


def _mean_weights(recording) -> np.ndarray:
    """Per sample: 1 / (samples on the segments) for a sample on a stop or spin segment, else 0; the run's mean
    bias (what the drift model reports, as batch_model does and as the simulator's truth is defined) is the
    sum of these times the bias path."""
    on = np.zeros(len(recording.t), bool)
    for seg in recording.segments:
        if seg.kind in ("stop", "spin"):
            on[recording.segment_samples(seg)] = True
    return on / max(int(on.sum()), 1)


def _filter_pass(recording, mountings: list[_Mounting], filt: "_Filter", limits: Limits,
                 iterations: int, final: bool = True, shaft_s1: np.ndarray | None = None,
                 history: "EstimateHistory | None" = None) -> list[dict]:
    """One pass of the filter over every mounting; returns per-mounting diagnostics (NIS per block...).

    Each mounting is filtered ``iterations`` times from the same starting covariance: the first run
    linearises (alignment, references) about the estimate the mounting starts with, every further run about
    the previous run's result, with the starting estimate kept as the prior mean (the error state starts at
    start - linearisation point), as in an iterated EKF; nothing is counted twice.
    shaft_s1: the shaft s1 in ENU (Earth rate modelled): each alignment then takes its azimuth from it.
    history: filled with the estimate after every block of a linearised pass (see :class:`EstimateHistory`).
    """
    g = filt.g
    out = []
    linear = final and LINEARISED_FINAL_PASS
    if linear:
        iterations = 1
    weights = _mean_weights(recording) if filt.drifting else None
    t_previous = None  # the last sample of the previous mounting (the bias walks on through the remount)
    for mt in mountings:
        sl = mt.sl
        t, f, w = recording.t[sl], np.ascontiguousarray(recording.accel[sl]), np.ascontiguousarray(recording.gyro[sl])
        k_start = mt.align.stop - 1 - sl.start
        mean_weight = None
        if weights is not None:
            mean_weight = np.ascontiguousarray(weights[sl])
            filt.walk(0.0 if t_previous is None else t[k_start] - t_previous, float(mean_weight[:k_start + 1].sum()))
        t_previous = t[mt.ends[-1]] if len(mt.ends) else t[k_start]
        theta0, P0 = filt.theta(), filt.P.copy()
        for it in range(iterations):
            m0 = np.zeros(filt.n)
            if it:
                lin = filt.theta()
                if filt.drifting:  # the running mean restarts where this mounting started it
                    lin[filt.i_acc - 3:] = theta0[filt.i_acc - 3:]
                filt.set_theta(lin)
                filt.P = P0.copy()
            shaft = None
            if shaft_s1 is not None and mt.ref.axis_raw is not None:
                shaft = (mt.ref.shaft_sign * (filt.S_w @ mt.ref.axis_raw), shaft_s1)
            A = filt.align(recording.accel[mt.align], mt.ref.f_reg[mt.align.start - sl.start:mt.align.stop - sl.start],
                           shaft)
            if it:
                m0[3:] = theta0 - lin
                m0[0:3] = A @ m0[3:]
            mt.ref.attach(filt.L, k_start, filt.S_w)
            if linear:  # the nominal alignment's tilt error follows the parameter errors' mean
                filt.m[0:3] = A @ filt.m[3:]
            status, block, nis, znorm = filt.run(t, f, w, mt.ref, mt.ends, mt.update, k_start,
                                                 limits.innovation_rad * g, m0, linear=linear,
                                                 keep_history=history is not None, mean_weight=mean_weight,
                                                 stop=mt.stop)
            if status:
                when = t[mt.ends[min(block, len(mt.ends) - 1)]]
                what = "non-finite state" if status == 1 else (
                    f"innovation {znorm[block]:.3g} m/s^2 (attitude error > {limits.innovation_rad} rad, outside "
                    "the linear zone)")
                raise SolverDiverged(f"EKF diverged in mounting {mt.number} at t = {when:.2f} s: {what}" + _ADVICE)
            filt.renormalise()
            if history is not None and linear:
                history.labels = filt.labels()
                history.add(mt.number, t[mt.ends], *filt.last_history)
            _check_parameters(copy.deepcopy(filt).estimate() if linear else filt, limits, mt.number)
        ok = np.isfinite(nis)
        t_end, nis = t[mt.ends][ok], nis[ok]
        if final:  # the consistency test applies to the result, not to a linearisation pass
            _check_nis_windows(nis, t_end, limits, mt.number)
        out.append({"mounting": int(mt.number), "blocks": int(len(mt.ends)), "nis": nis, "t_end": t_end,
                    "accel_regressor_rms_m_s2": mt.ref.fit_rms, "shaft_gyro_scale": mt.ref.kappa})
    return out


def solve_ekf(recording, gauge: str = "symmetric", init: Calibration | None = None, lever_arm: bool = False,
              noise=None, prior: Prior | None = None, limits: Limits | None = None, passes: int = 2,
              iterations: int = 1, anneal: float = 30.0, history: "EstimateHistory | None" = None,
              g_sensitivity: bool = False, drift: tuple[float, float] | None = None) -> Calibration:
    """Calibrate a recording with the generalized Kalman filter; returns a Calibration (method 'ekf') with the
    filter's covariance over the parameter vector of model.py in ``gauge`` and the consistency figures in
    ``extra``.

    init: starting point (default: nominal S = I, b = 0), e.g. the FFT solution; it is moved to ``gauge``.
    noise: (sigma_f m/s^2, sigma_w rad/s) white noise per sample; estimated from the stops when None.
    prior: 1-sigma of the initial errors (default :class:`Prior`).
    passes: the filter runs this many times over the recording, each pass starting from the previous one's
    estimate with the same prior (algorithms.md 4.3, "repeated passes"); the noise assumed goes geometrically
    from ``anneal`` times the sensor's (at least ANNEAL_MIN_*) in the first pass down to the sensor's in the
    last. The first pass, with its gentle gains, survives the linearisation errors of a nominal start; the last
    is a linearised filter about the previous pass's estimate (module docstring, item 2; with passes=1 about
    the start itself), repeated about its own result while that moves a parameter by more than
    RELINEARISE_SIGMA (at most RELINEARISE_MAX runs; ``extra.linearisations``, ``extra.last_step_sigma``).
    A linearisation pass that diverges is repeated once with ANNEAL_RETRY times more noise. The result and its covariance are those of the last pass alone, so no data are counted twice.
    iterations: runs per mounting inside a feedback pass (iterated EKF: each further run linearises about the
    previous run's result, the starting estimate kept as the prior mean); the linearised last pass runs once.
    history: an :class:`EstimateHistory` to fill with the result pass's estimate after every block (opt-in: it
    costs two arrays of blocks x parameters; the report plots it).
    g_sensitivity: estimate the gyro's G (+9 states, w = S_w w' + b_w + G f on the calibrated specific force;
    started from init's G or zero, prior Prior.g_sensitivity). drift: (q_f, q_w), the biases' random-walk
    intensities (m/s^2/sqrt(s), rad/s/sqrt(s), from benchctl.calib.noise), or None for constant biases: the bias
    states then walk (process noise q^2 dt, also through the remounts) and six more states carry the run's mean
    bias, which is the reported bias (its sigma that of the mean), as in the ML solver (:func:`_run_blocks`).
    Raises :class:`SolverDiverged` (with what to try) instead of returning a diverged result.
    """
    prior = prior or Prior()
    limits = limits or Limits()
    if history is not None:
        history.gauge = gauge
    if passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    D = gauge_basis(gauge)
    recording = as_experiment(recording)  # the one description of the experiment (segments, site)
    recording.require_turntable("Kalman (ekf)")
    g = float(recording.site.gravity)
    if noise is None:
        sigma_f, sigma_w = estimate_noise(recording)
        noise_source = "stops"
    else:
        sigma_f, sigma_w = (max(float(noise[0]), SIGMA_FLOOR_F), max(float(noise[1]), SIGMA_FLOOR_W))
        noise_source = "given"

    G0 = np.zeros((3, 3)) if g_sensitivity else None
    if init is None:
        start = (np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), G0)
    else:
        c = init.in_gauge(gauge) if init.gauge != gauge else init
        S_f = 0.5 * (c.S_f + c.S_f.T) if gauge == "symmetric" else np.triu(c.S_f)
        if g_sensitivity and c.G is not None:
            G0 = np.array(c.G, float)
        start = (S_f, c.b_f, c.S_w, c.b_w, c.lever_arm_m if c.lever_arm_m is not None else np.zeros(3), G0)
    if drift is not None:
        drift = (float(drift[0]), float(drift[1]))
    mountings = _prepare(recording, lever_arm)
    omega_n, shaft_s1 = earth_rate_nav(recording.site), None
    if np.any(omega_n):  # the Earth rate needs the azimuth: the shaft's, from the site (validated with it)
        shaft_s1 = shaft_nav(float(recording.site.shaft_azimuth_deg or 0.0))
    # noise of each pass: geometric from the annealed first pass down to the sensor's (see the docstring); a
    # linearisation pass that diverges is repeated with ANNEAL_RETRY times more noise (gentler gains)
    initial = start
    for attempt in range(ANNEAL_RETRIES + 1):
        a_k = anneal * ANNEAL_RETRY**attempt
        first = (max(a_k * sigma_f, ANNEAL_MIN_F), max(a_k * sigma_w, ANNEAL_MIN_W))
        start = initial
        try:
            for k in range(passes):
                x = k / (passes - 1) if passes > 1 else 1.0
                # the noise is estimated on raw samples; the filter's is that of the calibrated ones (S n)
                gain_f, gain_w = (float(np.sqrt(np.mean(np.linalg.svd(S, compute_uv=False) ** 2)))
                                  for S in start[0:4:2])
                sf = first[0] ** (1 - x) * (sigma_f * gain_f) ** x
                sw = first[1] ** (1 - x) * (sigma_w * gain_w) ** x
                final = k == passes - 1
                # the linearised last pass is repeated about its own result (Gauss-Newton) while that moves
                # any parameter by more than RELINEARISE_SIGMA of its sigma: a poor first pass (e.g. the
                # annealing floor far above a quiet gyro's noise) leaves the point too far for one step
                for lin in range(RELINEARISE_MAX if final and LINEARISED_FINAL_PASS else 1):
                    filt = _Filter(*start[:5], gauge, lever_arm, g, sf, sw, prior, omega_n, G=start[5],
                                   drift=drift)
                    theta_lin = filt.result_theta()
                    if history is not None:
                        history.clear()  # the history of the result's own run only
                    try:
                        per_mounting = _filter_pass(recording, mountings, filt, limits, iterations, final=final,
                                                    shaft_s1=shaft_s1, history=history if final else None)
                        filt.estimate()  # a linearised pass leaves its estimate in the error mean
                    except SolverDiverged as exc:
                        raise SolverDiverged(f"pass {k + 1} of {passes}: {exc}", not final) from None
                    b_f, b_w = (filt.acc[0:3].copy(), filt.acc[3:6].copy()) if filt.drifting else (
                        filt.b_f.copy(), filt.b_w.copy())
                    start = (filt.S_f.copy(), b_f, filt.S_w.copy(), b_w, filt.r.copy(),
                             filt.G.copy() if filt.gsens else None)
                    linearisations = lin + 1
                    sd = np.sqrt(np.maximum(np.diag(filt.result_covariance()), 1e-300))
                    last_step = float(np.max(np.abs(filt.result_theta() - theta_lin) / sd))
                    if last_step < RELINEARISE_SIGMA:
                        break
            break
        except SolverDiverged as exc:
            if not exc.args[1] or attempt == ANNEAL_RETRIES:
                raise SolverDiverged(exc.args[0]) from None

    nis_cat = np.concatenate([pm["nis"] for pm in per_mounting])
    cov = filt.file_covariance()
    b_f, b_w = (filt.acc[0:3].copy(), filt.acc[3:6].copy()) if filt.drifting else (filt.b_f.copy(), filt.b_w.copy())
    G = filt.G.copy() if filt.gsens else None
    extra = {
        "nis_per_dof": float(np.mean(nis_cat) / 3.0),
        "nis_fraction_above_chi2_99": float(np.mean(nis_cat > CHI2_3DOF_99)),
        "mountings": [{"mounting": pm["mounting"], "blocks": pm["blocks"],
                       "nis_per_dof": float(np.mean(pm["nis"]) / 3.0),
                       "nis_per_dof_last_third": float(np.mean(pm["nis"][2 * len(pm["nis"]) // 3:]) / 3.0),
                       "accel_regressor_rms_m_s2": pm["accel_regressor_rms_m_s2"],
                       "shaft_gyro_scale": pm["shaft_gyro_scale"]} for pm in per_mounting],
        "noise": {"sigma_f_m_s2": sigma_f, "sigma_w_rad_s": sigma_w, "source": noise_source},
        "start": "nominal" if init is None else f"init ({init.method})",
        "passes": passes,
        "linearisations": linearisations,  # runs of the last pass (relinearised about its own result)
        "last_step_sigma": last_step,  # largest parameter change of the last run, in its sigma
        "anneal": a_k if passes > 1 else None,
        "block_s": {"moving": BLOCK_MOVING_S, "stop": BLOCK_STOP_S},
        "lever_arm_estimated": bool(lever_arm),
        "g_sensitivity_estimated": bool(filt.gsens),
        "drift": None if drift is None else {
            "random_walk": {"accelerometer_m_s2_per_sqrt_s": drift[0], "gyroscope_rad_s_per_sqrt_s": drift[1]},
            "model": "bias random walk in the filter; the reported bias is the run's mean (six states)",
            "bias_at_end": {"accelerometer_m_s2": filt.b_f.tolist(), "gyroscope_rad_s": filt.b_w.tolist()}},
    }
    if shaft_s1 is not None:
        extra["earth_rate"] = ("modelled: each mounting's azimuth from the site's shaft azimuth and the spin axis; "
                               "its coupling into the attitude error (Omega x beta) is neglected")
    return Calibration(S_f=filt.S_f.copy(), b_f=b_f, S_w=filt.S_w.copy(), b_w=b_w, G=G,
                       gauge=gauge, method="ekf", lever_arm_m=filt.r.copy() if lever_arm else None,
                       covariance=cov, residuals={**_stop_residuals(recording, filt.S_f, b_f, filt.S_w, b_w, G),
                                                  "nis_per_dof": extra["nis_per_dof"]}, extra=extra)


# ----------------------------------------------------------------------------------------------- checks
_ADVICE = ("; try --init fft (start from the spectral solution), a wider prior, or check that the recording's "
           "segments and units (m/s^2, rad/s) are right")


def _check_parameters(filt: _Filter, limits: Limits, m) -> None:
    I3 = np.eye(3)
    bad = []
    if np.max(np.abs(filt.S_f - I3)) > limits.matrix:
        bad.append(f"|S_f - I| = {np.max(np.abs(filt.S_f - I3)):.3g}")
    if np.max(np.abs(filt.S_w - I3)) > limits.matrix:
        bad.append(f"|S_w - I| = {np.max(np.abs(filt.S_w - I3)):.3g}")
    if np.max(np.abs(filt.b_f)) > limits.accel_bias_m_s2:
        bad.append(f"|b_f| = {np.max(np.abs(filt.b_f)):.3g} m/s^2")
    if np.max(np.abs(filt.b_w)) > limits.gyro_bias_rad_s:
        bad.append(f"|b_w| = {np.max(np.abs(filt.b_w)):.3g} rad/s")
    if bad:
        raise SolverDiverged(f"EKF diverged by the end of mounting {m}: parameters out of range ("
                             + ", ".join(bad) + ")" + _ADVICE)


def _check_nis_windows(nis: np.ndarray, t_end: np.ndarray, limits: Limits, m) -> None:
    """Sustained excess of the normalised innovations over a window of ``nis_window_s``."""
    if len(nis) == 0:
        return
    c = np.concatenate([[0.0], np.cumsum(nis)])
    lo = np.searchsorted(t_end, t_end - limits.nis_window_s, side="left")
    full = t_end - t_end[0] >= limits.nis_window_s
    if not np.any(full):
        return
    i = np.flatnonzero(full)
    mean = (c[i + 1] - c[lo[i]]) / (i + 1 - lo[i]) / 3.0
    worst = int(np.argmax(mean))
    if mean[worst] > limits.nis_limit:
        raise SolverDiverged(
            f"EKF inconsistent in mounting {m}: normalised innovations average {mean[worst]:.3g} per degree of "
            f"freedom over the {limits.nis_window_s:g} s before t = {t_end[i[worst]]:.2f} s "
            f"(expected about 1)" + _ADVICE)


def _stop_residuals(recording, S_f, b_f, S_w, b_w, G) -> dict:
    """With the final calibration: RMS of |f| - g and of the calibrated rate over the stop segments."""
    g = float(recording.site.gravity)
    df, w = [], []
    for seg in recording.segments:
        if seg.kind == "stop":
            sl = recording.segment_samples(seg)
            f = recording.accel[sl] @ S_f.T + b_f
            df.append(np.linalg.norm(f, axis=1) - g)
            w.append(recording.gyro[sl] @ S_w.T + b_w + (0.0 if G is None else f @ G.T))
    if not df:
        return {}
    return {"accel_rms": float(np.sqrt(np.mean(np.concatenate(df) ** 2))),
            "gyro_rms": float(np.sqrt(np.mean(np.concatenate(w) ** 2)))}
