"""Truth model of the bench: shaft motion, gravity, Earth rate, lever arm, sensor errors and noise.

Frames (DESIGN.md section 3): n local level ENU; s stand frame (s1 along the shaft, s2 in the vertical plane
through it, s3 = s1 x s2); e shaft frame, turned about s1 by the table angle theta; z the instrument frame.
A mounting is the fixed rotation C_ze (columns: e1, e2, e3 written in z). The true signals are

    f_z = C_zn (0, 0, g) - theta_dot^2 r_perp + theta_ddot (e1 x r)          (specific force, m/s^2)
    w_z = theta_dot e1 + C_zn Omega_n                                          (angular rate, rad/s)

and the raw outputs invert the calibration model f = S_f f' + b_f, w = S_w w' + b_w + G f (seed paper eq. 1 with
the gyro's g-sensitivity G, DESIGN.md section 8): f' = S_f^-1 (f_z - b_f(t)) + noise,
w' = S_w^-1 (w_z - b_w(t) - G f_z) + noise. The biases may wander (a random walk per channel, intensity per
sqrt(s)) and follow the IMU's temperature (b(T) = b + k (T - T_ref), the IMU self-heating from power-on as
T = T_amb + dT (1 - exp(-t / tau))); a finite measurement range saturates the raw output and sets the MTi
status word's clipping bits (protocols.md 1.7: bits 8..10 accelerometer x, y, z; 11..13 gyro x, y, z).

Everything is vectorised over sample times and deterministic for a seed.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field, replace

import numpy as np

EARTH_RATE_RAD_S = 7.292115e-5
STANDARD_GRAVITY_M_S2 = 9.81

# Nominal mounting for an IMU axis along the shaft: columns are e1, e2, e3 in z (a proper rotation).
_NOMINAL_AXES = {
    "+x": np.eye(3),
    "+y": np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float),
    "+z": np.array([[0, 1, 0], [0, 0, 1], [1, 0, 0]], float),
}


def nominal_mounting(axis: str) -> np.ndarray:
    """C_ze for an IMU axis ('+x' ... '-z') along the shaft; a '-' mounting is the '+' one turned 180 deg
    about e3 (flipped on the fixture), so the axis points the other way along the shaft."""
    if axis in _NOMINAL_AXES:
        return _NOMINAL_AXES[axis].copy()
    if len(axis) == 2 and axis[0] == "-" and "+" + axis[1] in _NOMINAL_AXES:
        return _NOMINAL_AXES["+" + axis[1]] @ np.diag([-1.0, -1.0, 1.0])
    raise ValueError(f"mounting axis must be one of +x -x +y -y +z -z, got {axis!r}")


# ----------------------------------------------------------------------------------------------- site
@dataclass(frozen=True)
class Site:
    """Where the bench stands. tilt_rad: shaft elevation above the horizontal (beta); azimuth of s1 in degrees
    clockwise from North. earth_rate: whether the truth contains the Earth's rotation."""

    gravity_m_s2: float = STANDARD_GRAVITY_M_S2
    latitude_deg: float = 55.7
    shaft_azimuth_deg: float = 0.0
    tilt_rad: float = 0.0
    earth_rate: bool = False

    def stand_to_nav(self) -> np.ndarray:
        """C_ns: columns s1, s2, s3 in ENU."""
        a, b = np.radians(self.shaft_azimuth_deg), self.tilt_rad
        s1 = np.array([np.cos(b) * np.sin(a), np.cos(b) * np.cos(a), np.sin(b)])
        s2 = np.array([-np.sin(b) * np.sin(a), -np.sin(b) * np.cos(a), np.cos(b)])
        return np.column_stack([s1, s2, np.cross(s1, s2)])

    def earth_rate_nav(self) -> np.ndarray:
        """Earth rate in ENU (rad/s), zero when the site has it off."""
        if not self.earth_rate:
            return np.zeros(3)
        lat = np.radians(self.latitude_deg)
        return EARTH_RATE_RAD_S * np.array([0.0, np.cos(lat), np.sin(lat)])


# ----------------------------------------------------------------------------------------------- sensors
@dataclass(frozen=True)
class SensorErrors:
    """True calibration: f = S_f f' + b_f, w = S_w w' + b_w + G f; lever_arm_m: accelerometer offset from the
    shaft axis, in z (m). Noise: white, per sample (m/s^2, rad/s). G: g-sensitivity, (rad/s)/(m/s^2).
    bias_rw_f / bias_rw_w: bias random walk, m/s^2/sqrt(s) and rad/s/sqrt(s) per channel (batch simulation).
    temp_coeff_f / temp_coeff_w: bias temperature coefficients (m/s^2/K, rad/s/K) about temp_ref_c.
    accel_range_m_s2 / gyro_range_rad_s: measurement range of the raw output (None: unlimited)."""

    S_f: np.ndarray = field(default_factory=lambda: np.eye(3))
    b_f: np.ndarray = field(default_factory=lambda: np.zeros(3))
    S_w: np.ndarray = field(default_factory=lambda: np.eye(3))
    b_w: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lever_arm_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    sigma_f: float = 1e-3
    sigma_w: float = 1e-3
    G: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    bias_rw_f: float = 0.0
    bias_rw_w: float = 0.0
    temp_coeff_f: np.ndarray = field(default_factory=lambda: np.zeros(3))
    temp_coeff_w: np.ndarray = field(default_factory=lambda: np.zeros(3))
    temp_ref_c: float = 25.0
    accel_range_m_s2: float | None = None
    gyro_range_rad_s: float | None = None

    # 1-sigma spreads of the true errors by grade: (matrix entries, accel bias m/s^2, gyro bias rad/s)
    GRADES = {
        "mems": (1e-2, 5e-2, np.radians(500.0 / 3600.0)),
        "tactical": (1e-3, 5e-3, np.radians(1.0 / 3600.0)),
    }

    @classmethod
    def random(cls, rng: np.random.Generator, grade: str = "mems", **overrides) -> "SensorErrors":
        """True errors drawn for a sensor grade: S = I + s N(0,1) (full 3x3), b ~ N(0, sigma_b)."""
        try:
            s, bf, bw = cls.GRADES[grade]
        except KeyError:
            raise ValueError(f"grade must be one of {sorted(cls.GRADES)}, got {grade!r}") from None
        errors = cls(
            S_f=np.eye(3) + s * rng.standard_normal((3, 3)),
            b_f=bf * rng.standard_normal(3),
            S_w=np.eye(3) + s * rng.standard_normal((3, 3)),
            b_w=bw * rng.standard_normal(3),
        )
        return replace(errors, **overrides)

    def raw(self, f_z: np.ndarray, w_z: np.ndarray, rng: np.random.Generator | None, db_f=0.0, db_w=0.0):
        """Raw outputs (f', w') for true signals (N,3), with white noise when ``rng`` is given. db_f, db_w: bias
        changes (N,3) about b_f, b_w in calibrated units (drift, temperature), m/s^2 and rad/s."""
        f_raw = np.linalg.solve(self.S_f, (f_z - self.b_f - db_f).T).T
        w_raw = np.linalg.solve(self.S_w, (w_z - self.b_w - db_w - f_z @ np.asarray(self.G).T).T).T
        if rng is not None:
            f_raw = f_raw + self.sigma_f * rng.standard_normal(f_raw.shape)
            w_raw = w_raw + self.sigma_w * rng.standard_normal(w_raw.shape)
        return f_raw, w_raw

    def saturate(self, f_raw: np.ndarray, w_raw: np.ndarray):
        """(f', w', status) with the outputs held at the measurement range and the MTi status word's clipping
        bits (8 + axis for the accelerometers, 11 + axis for the gyros) set where they are."""
        status = np.zeros(len(f_raw), np.int64)
        out = []
        for y, limit, bit0 in ((f_raw, self.accel_range_m_s2, 8), (w_raw, self.gyro_range_rad_s, 11)):
            if limit is None:
                out.append(y)
                continue
            over = np.abs(y) >= limit
            status |= (over.astype(np.int64) << (bit0 + np.arange(3))).sum(axis=1)
            out.append(np.clip(y, -limit, limit))
        return out[0], out[1], status


# ----------------------------------------------------------------------------------------------- motion
class ShaftTrajectory:
    """Table angle, rate and acceleration on a time line, driven by rate commands with an acceleration limit.

    The nominal motion is piecewise constant acceleration (knots t_i, theta_i, rate_i, accel_i). The rate
    non-uniformity of a real shaft is modelled as periodic in the table angle: theta = phi + A sin(phi + psi)
    with phi the nominal angle and A = ``wobble_rad``. Thread-safe: the emulated drive commands while the
    emulated IMU samples. Commands must come in non-decreasing time; states may be asked for any t >= t0.
    """

    def __init__(self, angle0_rad: float = 0.0, t0_s: float = 0.0, wobble_rad: float = 0.0,
                 wobble_phase_rad: float = 0.0):
        self.wobble_rad = float(wobble_rad)
        self.wobble_phase_rad = float(wobble_phase_rad)
        self._lock = threading.Lock()
        # knots: start time, nominal angle, rate, acceleration (constant until the next knot)
        self._t = [float(t0_s)]
        self._theta = [float(angle0_rad)]
        self._rate = [0.0]
        self._accel = [0.0]

    def _nominal(self, t: np.ndarray):
        t_k = np.asarray(self._t)
        i = np.clip(np.searchsorted(t_k, t, side="right") - 1, 0, None)
        dt = t - t_k[i]
        acc = np.asarray(self._accel)[i]
        rate = np.asarray(self._rate)[i] + acc * dt
        theta = np.asarray(self._theta)[i] + np.asarray(self._rate)[i] * dt + 0.5 * acc * dt * dt
        return theta, rate, acc

    def _add_knot(self, t: float, accel: float) -> None:
        theta, rate, _ = self._nominal(np.array([t]))
        if t < self._t[-1]:
            raise ValueError(f"shaft command at t={t} s is earlier than the last one at {self._t[-1]} s")
        if t == self._t[-1]:
            self._t.pop(), self._theta.pop(), self._rate.pop(), self._accel.pop()
        self._t.append(t)
        self._theta.append(float(theta[0]))
        self._rate.append(float(rate[0]))
        self._accel.append(float(accel))

    def command_rate(self, t_s: float, rate_rad_s: float, accel_rad_s2: float) -> float:
        """Ramp from the state at ``t_s`` to ``rate_rad_s`` at ``accel_rad_s2`` (> 0); returns the time the rate
        is reached. A later command replaces the rest of this one."""
        if accel_rad_s2 <= 0:
            raise ValueError(f"acceleration limit must be > 0 rad/s^2, got {accel_rad_s2}")
        with self._lock:
            # drop knots after t_s (a new command overrides a ramp in progress)
            while len(self._t) > 1 and self._t[-1] > t_s:
                self._t.pop(), self._theta.pop(), self._rate.pop(), self._accel.pop()
            _, rate_now, _ = self._nominal(np.array([float(t_s)]))
            delta = rate_rad_s - float(rate_now[0])
            if abs(delta) < 1e-15:
                self._add_knot(float(t_s), 0.0)
                return float(t_s)
            t_reach = float(t_s) + abs(delta) / accel_rad_s2
            self._add_knot(float(t_s), np.sign(delta) * accel_rad_s2)
            self._add_knot(t_reach, 0.0)
            # land exactly on the commanded rate (no rounding drift over long spins)
            self._rate[-1] = float(rate_rad_s)
            return t_reach

    def state(self, t_s):
        """(theta rad, rate rad/s, accel rad/s^2) at time(s) ``t_s``, wobble included."""
        scalar = np.ndim(t_s) == 0
        t = np.atleast_1d(np.asarray(t_s, float))
        with self._lock:
            phi, phi_dot, phi_ddot = self._nominal(t)
        a, arg = self.wobble_rad, phi + self.wobble_phase_rad
        theta = phi + a * np.sin(arg)
        rate = phi_dot * (1.0 + a * np.cos(arg))
        accel = phi_ddot * (1.0 + a * np.cos(arg)) - a * phi_dot**2 * np.sin(arg)
        if scalar:
            return float(theta[0]), float(rate[0]), float(accel[0])
        return theta, rate, accel


# ----------------------------------------------------------------------------------------------- signals
def true_signals(site: Site, C_ze: np.ndarray, theta, rate, accel, lever_arm_m=np.zeros(3)):
    """True specific force f_z (N,3) m/s^2 and angular rate w_z (N,3) rad/s for table states (N,)."""
    theta, rate, accel = (np.atleast_1d(np.asarray(x, float)) for x in (theta, rate, accel))
    c, s = np.cos(theta), np.sin(theta)
    C_sn = site.stand_to_nav().T
    f_s = C_sn @ np.array([0.0, 0.0, site.gravity_m_s2])  # gravity reaction, stand frame
    u_s = C_sn @ site.earth_rate_nav()
    # rotate stand -> shaft frame about s1 by theta: v_e = Rx(theta)^T v_s
    def to_e(v):
        return np.column_stack([np.full_like(theta, v[0]), c * v[1] + s * v[2], -s * v[1] + c * v[2]])
    f_z = to_e(f_s) @ C_ze.T
    w_z = to_e(u_s) @ C_ze.T + rate[:, None] * C_ze[:, 0]
    r = np.asarray(lever_arm_m, float)
    if np.any(r):
        e1 = C_ze[:, 0]
        r_perp = r - e1 * (e1 @ r)
        f_z = f_z - (rate**2)[:, None] * r_perp + accel[:, None] * np.cross(e1, r)
    return f_z, w_z


def random_fixture_error(rng: np.random.Generator, sigma_deg: float = 2.0) -> np.ndarray:
    """A small rotation (1-sigma ``sigma_deg`` per axis) applied to the nominal mounting."""
    from scipy.spatial.transform import Rotation  # here: commands that only name the grades import this module

    return Rotation.from_rotvec(np.radians(sigma_deg) * rng.standard_normal(3)).as_matrix()


# ----------------------------------------------------------------------------------------------- world
class World:
    """The simulated bench for the emulators: site, true errors, the current mounting, the shaft and noise."""

    def __init__(self, site: Site, errors: SensorErrors, rng: np.random.Generator,
                 shaft: ShaftTrajectory | None = None, fixture_sigma_deg: float = 2.0,
                 temperature_c: float = 25.0, wobble_rad: float = 0.0):
        self.site, self.errors, self.rng = site, errors, rng
        self.shaft = shaft or ShaftTrajectory(angle0_rad=rng.uniform(0, 2 * np.pi), wobble_rad=wobble_rad,
                                              wobble_phase_rad=rng.uniform(0, 2 * np.pi))
        self.fixture_sigma_deg = fixture_sigma_deg
        self.temperature_c = temperature_c
        self._lock = threading.Lock()
        self.C_ze = random_fixture_error(rng, fixture_sigma_deg) @ nominal_mounting("+x")

    @classmethod
    def default(cls, seed: int = 1, grade: str = "mems", site: Site | None = None, wobble_rad: float = 0.0,
                **error_overrides) -> "World":
        """A world with true errors drawn for ``grade`` (overrides: SensorErrors fields, e.g. sigma_f)."""
        rng = np.random.default_rng(seed)
        return cls(site or Site(), SensorErrors.random(rng, grade, **error_overrides), rng, wobble_rad=wobble_rad)

    def remount(self, axis: str) -> None:
        """The operator fixes the IMU with ``axis`` along the shaft (with a random fixture error)."""
        C = random_fixture_error(self.rng, self.fixture_sigma_deg) @ nominal_mounting(axis)
        with self._lock:
            self.C_ze = C

    def imu_raw(self, t_s):
        """Raw accelerometer (N,3) m/s^2, gyro (N,3) rad/s and temperature (N,) deg C at times ``t_s``."""
        t = np.atleast_1d(np.asarray(t_s, float))
        theta, rate, accel = self.shaft.state(t)
        with self._lock:
            C_ze = self.C_ze
            f_z, w_z = true_signals(self.site, C_ze, theta, rate, accel, self.errors.lever_arm_m)
            f_raw, w_raw = self.errors.raw(f_z, w_z, self.rng)
        return f_raw, w_raw, np.full(t.shape, self.temperature_c)


# ----------------------------------------------------------------------------------------------- batch plans
@dataclass(frozen=True)
class StopPlan:
    duration_s: float
    settle_s: float = 2.0


@dataclass(frozen=True)
class SpinPlan:
    rate_rad_s: float
    duration_s: float
    accel_rad_s2: float = 1.0
    settle_s: float = 2.0


@dataclass(frozen=True)
class MountingPlan:
    axis: str
    steps: tuple


@dataclass
class SimulatedRun:
    """A batch simulation: samples, steady segments (mounting, kind, start, end, rate) and the truth.

    status: the MTi status word per sample (clipping bits where the output saturated). bias_f / bias_w: the
    true biases per sample (N,3), calibrated units, with drift and temperature; mean_b_f / mean_b_w: their
    mean over the steady segments' samples (what a solver reports as the run's bias)."""

    t: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    temperature: np.ndarray
    segments: list[dict]
    errors: SensorErrors
    site: Site
    mountings_C_ze: list[np.ndarray]
    status: np.ndarray | None = None
    bias_f: np.ndarray | None = None
    bias_w: np.ndarray | None = None
    mean_b_f: np.ndarray | None = None
    mean_b_w: np.ndarray | None = None
    mean_temperature_c: float | None = None


def self_heating(t: np.ndarray, ambient_c: float = 25.0, rise_k: float = 0.0, tau_s: float = 300.0):
    """IMU temperature (deg C) warming from power-on at t = 0: T = T_amb + dT (1 - exp(-t / tau))."""
    return ambient_c + rise_k * (1.0 - np.exp(-np.asarray(t, float) / tau_s))


def bias_random_walk(t: np.ndarray, intensity: float, rng: np.random.Generator) -> np.ndarray:
    """A Wiener process (N,3) per channel sampled at times t (s), starting at 0 at t[0]; intensity per sqrt(s)."""
    dt = np.diff(np.asarray(t, float), prepend=t[0])
    return np.cumsum(intensity * np.sqrt(dt)[:, None] * rng.standard_normal((len(t), 3)), axis=0)


def simulate_plan(mountings: list[MountingPlan], errors: SensorErrors, site: Site, sample_rate_hz: float,
                  rng: np.random.Generator, wobble_rad: float = 0.0, fixture_sigma_deg: float = 2.0,
                  remount_gap_s: float = 20.0, noise: bool = True, self_heating_k: float = 0.0,
                  heating_tau_s: float = 300.0, ambient_c: float = 25.0) -> SimulatedRun:
    """Run a plan of mountings through the truth model.

    Each mounting starts at rest at a random table angle; a stop holds still for its settle time plus its
    duration; a spin ramps at its acceleration limit, settles, holds for its duration and ramps back to rest.
    Segments report only the steady parts. Samples are continuous within a mounting; mountings are separated
    by ``remount_gap_s`` without samples. The IMU clock runs on the sample grid k / sample_rate_hz. The bias
    random walks run on through the gaps; the temperature follows :func:`self_heating` from t = 0.
    """
    dt = 1.0 / sample_rate_hz
    t_all, fz_all, wz_all, segments, Cs = [], [], [], [], []
    k0 = 0  # index of the next sample on the IMU clock grid
    for m_index, mounting in enumerate(mountings, start=1):
        C_ze = random_fixture_error(rng, fixture_sigma_deg) @ nominal_mounting(mounting.axis)
        t0 = k0 * dt
        shaft = ShaftTrajectory(angle0_rad=rng.uniform(0, 2 * np.pi), t0_s=t0, wobble_rad=wobble_rad,
                                wobble_phase_rad=rng.uniform(0, 2 * np.pi))
        t = t0
        for step in mounting.steps:
            if isinstance(step, StopPlan):
                t += step.settle_s
                segments.append(dict(mounting=m_index, kind="stop", start=t, end=t + step.duration_s))
                t += step.duration_s
            elif isinstance(step, SpinPlan):
                t = shaft.command_rate(t, step.rate_rad_s, step.accel_rad_s2) + step.settle_s
                segments.append(dict(mounting=m_index, kind="spin", start=t, end=t + step.duration_s,
                                     rate=step.rate_rad_s))
                t = shaft.command_rate(t + step.duration_s, 0.0, step.accel_rad_s2)
            else:
                raise TypeError(f"unknown plan step {step!r}")
        k1 = int(np.floor(t / dt + 1e-9)) + 1
        tk = np.arange(k0, k1) * dt
        theta, rate, accel = shaft.state(tk)
        f_z, w_z = true_signals(site, C_ze, theta, rate, accel, errors.lever_arm_m)
        if any(np.any(x) for x in (errors.G, errors.bias_rw_f, errors.bias_rw_w, errors.temp_coeff_f,
                                   errors.temp_coeff_w, self_heating_k)) or errors.accel_range_m_s2 \
                or errors.gyro_range_rad_s:
            t_all.append(tk), fz_all.append(f_z), wz_all.append(w_z)  # raw outputs below, with the run's paths
        else:  # the ideal sensor: drawn here, in the order of earlier versions (same recordings for a seed)
            t_all.append(tk), fz_all.append(errors.raw(f_z, w_z, rng if noise else None)), wz_all.append(None)
        Cs.append(C_ze)
        k0 = k1 + int(round(remount_gap_s / dt))
    t = np.concatenate(t_all)
    # Segments hold whole samples of steady motion: the first grid point at or after the start, the last one
    # strictly before the end (a ramp may begin exactly at the end, where the acceleration is not zero).
    for seg in segments:
        seg["start"] = float(np.ceil(seg["start"] / dt - 1e-9) * dt)
        seg["end"] = float((np.ceil(seg["end"] / dt - 1e-9) - 1) * dt)
    temperature = self_heating(t, ambient_c, self_heating_k, heating_tau_s)
    db_f = (temperature - errors.temp_ref_c)[:, None] * np.asarray(errors.temp_coeff_f)
    db_w = (temperature - errors.temp_ref_c)[:, None] * np.asarray(errors.temp_coeff_w)
    status = None
    if wz_all[0] is None:
        accel = np.concatenate([fw[0] for fw in fz_all])
        gyro = np.concatenate([fw[1] for fw in fz_all])
    else:
        if errors.bias_rw_f:
            db_f = db_f + bias_random_walk(t, errors.bias_rw_f, rng)
        if errors.bias_rw_w:
            db_w = db_w + bias_random_walk(t, errors.bias_rw_w, rng)
        accel, gyro = errors.raw(np.concatenate(fz_all), np.concatenate(wz_all), rng if noise else None,
                                 db_f, db_w)
        accel, gyro, status = errors.saturate(accel, gyro)
    steady = np.zeros(len(t), bool)
    for seg in segments:
        steady[(t >= seg["start"] - 1e-9) & (t <= seg["end"] + 1e-9)] = True
    bias_f = errors.b_f + db_f
    bias_w = errors.b_w + db_w
    return SimulatedRun(t=t, accel=accel, gyro=gyro, temperature=temperature, segments=segments, errors=errors,
                        site=site, mountings_C_ze=Cs, status=status, bias_f=bias_f, bias_w=bias_w,
                        mean_b_f=bias_f[steady].mean(axis=0), mean_b_w=bias_w[steady].mean(axis=0),
                        mean_temperature_c=float(temperature[steady].mean()))
