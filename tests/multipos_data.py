"""Hand-made multi-position IMU data for the detector's and the importers' tests: a rest, then static poses
reached by smooth rotations about the IMU's centre, with white noise (no sensor errors)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

RATE = 100.0
G = 9.81


def multi_position(seed=0, n_poses=12, rest_s=10.0, hold_s=4.0, move_s=2.0, sigma_f=0.01, sigma_w=0.002,
                   spin_about_gravity=False):
    """Rest, then poses reached by smooth rotations of the IMU about its centre (body-frame rates), white noise.
    Returns t, accel, gyro (m/s^2, rad/s) and the true static intervals (s)."""
    rng = np.random.default_rng(seed)
    R = Rotation.identity()
    dt = 1 / RATE
    pieces_f, pieces_w, static = [], [], []
    t0 = 0.0

    def hold(R, seconds):
        n = int(seconds * RATE)
        pieces_f.append(np.tile(R.inv().apply([0, 0, G]), (n, 1)))
        pieces_w.append(np.zeros((n, 3)))
        return n

    n = hold(R, rest_s)
    static.append((t0, t0 + (n - 1) * dt))
    t0 += n * dt
    for _ in range(n_poses):
        axis = np.array([0.0, 0.0, 1.0]) if spin_about_gravity else rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        angle = 2 * np.pi if spin_about_gravity else rng.uniform(0.6, 2.0)
        m = int(move_s * RATE)
        s = np.arange(1, m + 1) / m
        if spin_about_gravity:  # a steady rate for all but 0.3 s at each end (trapezoid), integrating to 1
            profile_rate = np.minimum(1.0, np.minimum(s, 1 - s + 1 / m) * move_s / 0.3)
            profile_rate /= profile_rate.sum() * dt
        else:
            profile_rate = (1 - np.cos(2 * np.pi * s)) / move_s  # d/dt of a smooth 0 -> 1 ramp
        fs, ws = [], []
        for k in range(m):
            ws.append(axis * angle * profile_rate[k])
            R = R * Rotation.from_rotvec(axis * angle * profile_rate[k] * dt)
            fs.append(R.inv().apply([0, 0, G]))
        pieces_f.append(np.array(fs))
        pieces_w.append(np.array(ws))
        t0 += m * dt
        n = hold(R, hold_s)
        static.append((t0, t0 + (n - 1) * dt))
        t0 += n * dt
    f, w = np.vstack(pieces_f), np.vstack(pieces_w)
    t = np.arange(len(f)) * dt
    return t, f + sigma_f * rng.standard_normal(f.shape), w + sigma_w * rng.standard_normal(w.shape), static
