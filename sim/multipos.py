"""Simulated plans without a turntable: static poses reached by hand-like rotations, and Ferraris's procedure.

The truth model is ``physics.py``'s (site, sensor errors and noise through ``SensorErrors.raw``); this module
only supplies the motion: the IMU attitude C(t) (body z -> local level n, ENU) and its body rate, exactly.

A move from pose attitude C_i to C_{i+1} = C_i exp([rho x]) takes ``move_s`` seconds along

    C(t) = C_i exp([s(t) rho x]) exp([b(t) u x]),   s: minimum-jerk 0 -> 1,   b = beta sin(pi s),

u a unit vector across rho: the axis wanders during the move (as a hand's does) and comes back to rho's at the
end. Its body rate is exactly w = exp(-[b u x]) (s' rho) + b' u. At rest the IMU reads gravity and the Earth rate
only. Plans:

* :func:`multiposition_plan`: an initial rest, then ``n_poses`` poses, each a random rotation (axis uniform,
  angle 60-150 deg) from the one before; segments: ``pose`` for every rest and ``rotation`` for every move,
  adjacent (the rotation's samples run from the end of one pose to the start of the next).
* :func:`ferraris_plan`: six poses with +-x, +-y, +-z of the instrument frame up (random heading), then for each
  axis a rest with it up, a 360 deg turn about the vertical and a rest; segments: the six poses and the three
  rotations (angle 2 pi, axis +x/+y/+z, margins of rest inside), not adjacent to the poses, as imucal's
  section list gives them.
* :func:`vertical_table_plan`: a turntable spinning about the vertical: per mounting (an IMU axis up) stops and
  spins; segments stop/spin as the runner writes them, with the table's angle.

Everything is deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from sim.physics import STANDARD_GRAVITY_M_S2, SensorErrors, Site


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], float)


def _exp(rv: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.atleast_2d(rv)).as_matrix()


@dataclass
class MotionRun:
    """A simulated recording: samples, segments (dicts as in run.yaml), the truth and the true attitudes."""

    t: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    segments: list[dict]
    errors: SensorErrors
    site: Site
    attitude: np.ndarray  # (N,3,3) true C_nb per sample
    table: np.ndarray | None = None  # (M,3) t, angle, rate for a table plan
    G: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))


class _Timeline:
    """Accumulates the true attitude and body rate on the sample grid, segment by segment."""

    def __init__(self, fs: float, C0: np.ndarray):
        self.fs, self.C = fs, C0
        self.att, self.rate, self.segments = [], [], []
        self.k = 0

    @property
    def now(self) -> float:
        return self.k / self.fs

    def hold(self, seconds: float, kind: str | None = "pose", **seg) -> tuple[float, float]:
        n = int(round(seconds * self.fs))
        start = self.now
        self.att.append(np.broadcast_to(self.C, (n, 3, 3)))
        self.rate.append(np.zeros((n, 3)))
        self.k += n
        end = (self.k - 1) / self.fs
        if kind:
            self.segments.append(dict(kind=kind, start=start, end=end, **seg))
        return start, end

    def move(self, rho: np.ndarray, seconds: float, wander: np.ndarray | None = None,
             profile: str = "minimum-jerk") -> tuple[float, float]:
        """Rotate by exp([rho x]) in the body (module docstring); samples strictly inside the move."""
        n = int(round(seconds * self.fs))
        tau = (np.arange(1, n + 1)) / (n + 1)  # fraction of the move at each sample
        seconds = (n + 1) / self.fs  # the move spans the n samples inside it and the intervals at both ends
        if profile == "minimum-jerk":
            s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
            sd = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / seconds
        else:  # trapezoid-like smooth rate: raised-cosine ramps over 15 % at each end
            s, sd = _smooth_ramp(tau, seconds)
        if wander is None:
            wander = np.zeros(3)
        b = np.sin(np.pi * s)[:, None] * wander[None, :]
        bd = (np.pi * np.cos(np.pi * s) * sd)[:, None] * wander[None, :]
        A = _exp(s[:, None] * rho[None, :])
        Bm = _exp(b)
        start = self.now
        self.att.append(self.C @ A @ Bm)
        self.rate.append(np.einsum("nji,nj->ni", Bm, sd[:, None] * rho[None, :]) + bd)
        self.k += n
        self.C = self.C @ _exp(rho)[0]
        return start, (self.k - 1) / self.fs

    def arrays(self):
        return np.concatenate(self.att), np.concatenate(self.rate)


def _smooth_ramp(tau, seconds, edge=0.15):
    """Angle fraction s(tau) and its time derivative for a rate that rises and falls with raised cosines."""
    u = np.clip(tau, 0, 1)
    rate = np.where(u < edge, 0.5 * (1 - np.cos(np.pi * u / edge)),
                    np.where(u > 1 - edge, 0.5 * (1 - np.cos(np.pi * (1 - u) / edge)), 1.0))
    fine = np.linspace(0, 1, 20001)
    rf = np.where(fine < edge, 0.5 * (1 - np.cos(np.pi * fine / edge)),
                  np.where(fine > 1 - edge, 0.5 * (1 - np.cos(np.pi * (1 - fine) / edge)), 1.0))
    area = np.trapezoid(rf, fine) if hasattr(np, "trapezoid") else np.trapz(rf, fine)
    cum = np.concatenate([[0], np.cumsum(0.5 * (rf[1:] + rf[:-1]) * np.diff(fine))])
    s = np.interp(u, fine, cum) / area
    return s, rate / area / seconds


def _sense(tl: _Timeline, errors: SensorErrors, site: Site, rng, noise: bool, G: np.ndarray):
    att, rate = tl.arrays()
    g_n = np.array([0.0, 0.0, site.gravity_m_s2])
    f_z = np.einsum("nji,j->ni", att, g_n)  # C^T (0, 0, g): specific force at rest
    w_z = rate + np.einsum("nji,j->ni", att, site.earth_rate_nav())
    t = np.arange(len(f_z)) / tl.fs
    if np.any(G) and not np.any(getattr(errors, "G", 0.0)):
        w_z = w_z - f_z @ G.T  # raw() without a G of its own: fold it in here (w' = S_w^-1 (w - b_w - G f))
    f_raw, w_raw = errors.raw(f_z, w_z, rng if noise else None)
    return t, f_raw, w_raw, att


def random_attitude(rng) -> np.ndarray:
    return Rotation.random(random_state=rng).as_matrix()


def multiposition_plan(errors: SensorErrors, site: Site, rng: np.random.Generator, n_poses: int = 30,
                       sample_rate_hz: float = 100.0, rest_s: float = 20.0, pose_s: float = 4.0,
                       move_s: float = 2.0, wander_rad: float = 0.3, noise: bool = True,
                       G: np.ndarray | None = None, geometry_rng: np.random.Generator | None = None) -> MotionRun:
    """Initial rest, then ``n_poses`` poses joined by hand-like moves (module docstring). ``geometry_rng`` draws
    the poses and moves (default ``rng``, which draws the noise): one plan, many trials."""
    G = np.zeros((3, 3)) if G is None else np.asarray(G, float)
    geo = rng if geometry_rng is None else geometry_rng
    tl = _Timeline(sample_rate_hz, random_attitude(geo))
    tl.hold(rest_s)
    for _ in range(n_poses):
        axis = geo.standard_normal(3)
        axis /= np.linalg.norm(axis)
        rho = np.radians(geo.uniform(60, 150)) * axis
        u = np.cross(axis, geo.standard_normal(3))
        u *= wander_rad / np.linalg.norm(u)
        start, end = tl.move(rho, move_s, wander=u)
        tl.segments.append(dict(kind="rotation", start=start - 1 / sample_rate_hz, end=end + 1 / sample_rate_hz))
        tl.hold(pose_s)
    t, f, w, att = _sense(tl, errors, site, rng, noise, G)
    return MotionRun(t, f, w, tl.segments, errors, site, att, G=G)


def ferraris_plan(errors: SensorErrors, site: Site, rng: np.random.Generator, sample_rate_hz: float = 100.0,
                  pose_s: float = 6.0, turn_s: float = 3.0, margin_s: float = 0.5, noise: bool = True,
                  G: np.ndarray | None = None, box_sigma_rad: float = 1e-3) -> MotionRun:
    """Six +-axis poses, then three 360 deg turns about the vertical (module docstring). The box is square
    and flat to ``box_sigma_rad``: each placement tilts the axis up from the vertical by that (1 sigma)."""
    G = np.zeros((3, 3)) if G is None else np.asarray(G, float)

    def up(axis: np.ndarray) -> np.ndarray:
        """An attitude C_nb with body ``axis`` up (tilted by the box's flatness) and a random heading."""
        z = np.array([0.0, 0.0, 1.0])
        tilt = Rotation.from_rotvec(box_sigma_rad * np.append(rng.standard_normal(2), 0.0)).as_matrix()
        R = tilt @ Rotation.align_vectors(z[None], axis[None])[0].as_matrix()
        return _exp(np.array([0, 0, rng.uniform(0, 2 * np.pi)]))[0] @ R

    axes = [s * np.eye(3)[i] for i in range(3) for s in (1.0, -1.0)]
    tl = _Timeline(sample_rate_hz, up(axes[0]))
    for a in axes:
        tl.C = up(a)
        tl.hold(2.0, kind=None)  # placing the box
        tl.hold(pose_s)
    for i, name in enumerate("xyz"):
        tl.C = up(np.eye(3)[i])
        tl.hold(1.0, kind=None)
        start, _ = tl.hold(margin_s, kind=None)
        tl.move(2 * np.pi * np.eye(3)[i], turn_s, profile="ramp")
        _, end = tl.hold(margin_s, kind=None)
        tl.segments.append(dict(kind="rotation", start=start, end=end, angle=2 * np.pi, axis=f"+{name}"))
        tl.hold(1.0, kind=None)
    t, f, w, att = _sense(tl, errors, site, rng, noise, G)
    return MotionRun(t, f, w, tl.segments, errors, site, att, G=G)


CUBE_AXES = ("+x", "-x", "+y", "-y", "+z", "-z", (1, 1, 1), (-1, 1, -1), (1, -1, -1), (-1, -1, 1))


def vertical_table_plan(errors: SensorErrors, site: Site, rng: np.random.Generator,
                        axes=CUBE_AXES, sample_rate_hz: float = 100.0,
                        stop_s: float = 5.0, turns: float = 1.25, rate_rad_s: float = 2.0,
                        table_feedback: bool = True, noise: bool = True,
                        G: np.ndarray | None = None) -> MotionRun:
    """A table turning about the vertical: per mounting (``axes``: the IMU axis up) a stop, a move of ``turns``
    revolutions, a stop, a move back, a stop (segments stop/spin/stop/spin/stop with the spin's steady rate);
    the table feedback angle in ``table`` when asked. An axis is '+x' ... '-z' or a 3-vector; the default adds
    four cube diagonals to the six axes: poses along +-x, +-y, +-z alone leave the accelerometer's cross-axis
    terms undetermined."""
    G = np.zeros((3, 3)) if G is None else np.asarray(G, float)
    tl = _Timeline(sample_rate_hz, np.eye(3))
    table_t, table_angle = [], []
    angle = 0.0
    for m, name in enumerate(axes, start=1):
        if isinstance(name, str):
            a = (1.0 if name[0] == "+" else -1.0) * np.eye(3)["xyz".index(name[1])]
        else:
            a = np.asarray(name, float) / np.linalg.norm(name)
        z = np.array([0.0, 0.0, 1.0])
        tilt = Rotation.from_rotvec(np.radians(0.5) * rng.standard_normal(3)).as_matrix()  # fixture error
        tl.C = _exp(np.array([0, 0, rng.uniform(0, 2 * np.pi)]))[0] @ Rotation.align_vectors(
            z[None], (tilt @ a)[None])[0].as_matrix()
        tl.hold(1.0, kind=None)
        for direction in (1.0, -1.0):
            s0, s1 = tl.hold(stop_s, kind="stop", mounting=m)
            table_t.append([s0, s1]), table_angle.append([angle, angle])
            turn = direction * 2 * np.pi * turns
            secs = abs(turn) / rate_rad_s * 1.3
            m0, m1 = _table_turn(tl, turn, secs, table_t, table_angle, angle)
            angle += turn
            tl.segments.append(dict(kind="spin", mounting=m, start=m0 + 0.3 * secs, end=m1 - 0.3 * secs,
                                    rate=direction * rate_rad_s))
        s0, s1 = tl.hold(stop_s, kind="stop", mounting=m)
        table_t.append([s0, s1]), table_angle.append([angle, angle])
        tl.hold(1.0, kind=None)
    t, f, w, att = _sense(tl, errors, site, rng, noise, G)
    table = _table_feedback(table_t, table_angle) if table_feedback else None
    return MotionRun(t, f, w, tl.segments, errors, site, att, table=table, G=G)


def _table_turn(tl: _Timeline, turn: float, secs: float, table_t: list, table_angle: list, angle: float):
    """Turn the table by ``turn`` (rad) about the vertical in ``secs`` (smooth ramp profile), its feedback angle
    appended per sample; returns the move's (start, end) times."""
    up_body = tl.C.T @ np.array([0.0, 0.0, 1.0])
    k0 = tl.k
    m0, m1 = tl.move(turn * up_body, secs, profile="ramp")
    n = tl.k - k0
    frac, _ = _smooth_ramp(np.arange(1, n + 1) / (n + 1), (n + 1) / tl.fs)
    table_t.append(list(np.arange(k0, tl.k) / tl.fs)), table_angle.append(list(angle + turn * frac))
    return m0, m1


def _table_feedback(table_t: list, table_angle: list) -> np.ndarray:
    tt = np.concatenate([np.asarray(x, float) for x in table_t])
    ta = np.concatenate([np.asarray(x, float) for x in table_angle])
    keep = np.concatenate([[True], np.diff(tt) > 0])
    return np.column_stack([tt[keep], ta[keep], np.gradient(ta[keep], tt[keep])])


def vertical_table_steps(errors: SensorErrors, site: Site, rng: np.random.Generator, mountings,
                         sample_rate_hz: float = 100.0, noise: bool = True, G: np.ndarray | None = None,
                         fixture_deg: float = 0.5) -> MotionRun:
    """A table turning about the vertical through a procedure's steps: ``mountings`` is a list of (axis up:
    '+x' ... '-z', a 3-vector or None for a random one; steps: dicts with kind 'stop' or 'spin', duration_s,
    settle_s, and for a spin rate_rad_s, accel_rad_s2). A stop holds settle_s + duration_s (the segment its
    duration); a spin is one smooth turn (ramp profile) of the angle the table turns through its ramp up, settle
    and hold, lasting those and its ramp down, its segment the hold. The table feedback in ``table``."""
    G = np.zeros((3, 3)) if G is None else np.asarray(G, float)
    tl = _Timeline(sample_rate_hz, np.eye(3))
    table_t, table_angle, angle = [], [], 0.0
    z = np.array([0.0, 0.0, 1.0])
    for m, (name, steps) in enumerate(mountings, start=1):
        if name is None:
            a = random_attitude(rng)[2]
        elif isinstance(name, str):
            a = (1.0 if name[0] == "+" else -1.0) * np.eye(3)["xyz".index(name[1])]
        else:
            a = np.asarray(name, float) / np.linalg.norm(name)
        tilt = Rotation.from_rotvec(np.radians(fixture_deg) * rng.standard_normal(3)).as_matrix()
        tl.C = _exp(np.array([0, 0, rng.uniform(0, 2 * np.pi)]))[0] @ Rotation.align_vectors(
            z[None], (tilt @ a)[None])[0].as_matrix()
        tl.hold(1.0, kind=None)
        for step in steps:
            settle, duration = float(step.get("settle_s", 0.0)), float(step["duration_s"])
            if step["kind"] == "stop":
                s0, _ = tl.hold(settle, kind=None)
                _, s1 = tl.hold(duration, kind="stop", mounting=m)
                table_t.append([s0, s1]), table_angle.append([angle, angle])
                continue
            rate = float(step["rate_rad_s"])
            ramp = abs(rate) / float(step.get("accel_rad_s2") or 1.0)
            secs = 2 * ramp + settle + duration
            turn = rate * (ramp + settle + duration)
            m0, m1 = _table_turn(tl, turn, secs, table_t, table_angle, angle)
            angle += turn
            tl.segments.append(dict(kind="spin", mounting=m, start=m0 + ramp + settle, end=m1 - ramp, rate=rate))
        tl.hold(1.0, kind=None)
    t, f, w, att = _sense(tl, errors, site, rng, noise, G)
    return MotionRun(t, f, w, tl.segments, errors, site, att, table=_table_feedback(table_t, table_angle), G=G)


def standard_gravity() -> float:
    return STANDARD_GRAVITY_M_S2
