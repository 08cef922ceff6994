"""Static-interval detector: pose and rotation segments for a recording that comes without segments.

The thresholds come from the data's own initial rest (Tedaldi, Pretto & Menegatti, ICRA 2014, section IV-A):
over a centred window of ``window_s`` the detector computes, per sample,

    s_f(t) = sum_k var_window(f'_k) / sum_k var_rest(f'_k)              (accelerometer moving variance)
    s_w(t) = mean_window |w' - mean_rest(w')|^2 / sum_k var_rest(w'_k)   (gyro mean square about the rest's bias)

both 1 on average at rest whatever the units (m/s^2, rad/s or raw counts). A sample is static when
max(s_f, s_w) < k. The gyro statistic is a mean square about the rest's bias, not a variance, so that a smooth
rotation at a steady rate (about gravity, where the accelerometer barely changes) is not taken for a pose.
Static runs of at least ``min_pose_s`` become ``pose`` segments; the motion between two consecutive poses
(continuous samples, no gap in time) becomes a ``rotation`` segment with its angle and axis unknown.

k is ``threshold`` (default :data:`DEFAULT_THRESHOLD`), or, with ``sweep=True``, Tedaldi's sweep: every
k = 2 ... 10 is tried and the one whose poses give the smallest RMS residual of an accelerometer fit
(|S (f' - b)| = g, S upper triangular) is kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import uniform_filter1d

from benchctl.recording import Segment

DEFAULT_WINDOW_S = 1.0  # imu_tk's 101-sample window at 100 Hz
DEFAULT_THRESHOLD = 5.0  # x the rest's noise power; Tedaldi's sweep runs 2 ... 10
DEFAULT_MIN_POSE_S = 1.0
STILLNESS_MIN = 0.02  # var(diff) / (2 var) of a rest: ~1 for noise (0.6-0.9 in the peers' data), ~0 for motion
SWEEP_THRESHOLDS = tuple(float(k) for k in range(2, 11))
SWEEP_MIN_POSES = 12  # nine accelerometer parameters and some redundancy (imu_tk's minimum number of intervals)
GAP_SAMPLES = 5.0  # a step in time above this many sample periods is a gap: no rotation is integrated across it


class SegmentationError(ValueError):
    """The detector cannot segment this recording (no initial rest, too few samples); the message says why."""


@dataclass(frozen=True)
class Rest:
    """The initial rest the thresholds come from: its time span (s) and per-channel statistics in raw units."""

    start: float
    end: float
    accel_mean: np.ndarray
    accel_std: np.ndarray
    gyro_mean: np.ndarray
    gyro_std: np.ndarray
    given: bool  # True when the user stated it (--rest), False when found from the first window


@dataclass
class Detection:
    """What the detector found: segments (poses and the rotations between them) and how."""

    segments: list[Segment]
    rest: Rest
    threshold: float
    window_s: float
    min_pose_s: float
    swept: dict[float, float | None] = field(default_factory=dict)  # k -> RMS fit residual (sweep only)

    @property
    def poses(self) -> list[Segment]:
        return [s for s in self.segments if s.kind == "pose"]

    @property
    def rotations(self) -> list[Segment]:
        return [s for s in self.segments if s.kind == "rotation"]

    def meta(self) -> dict:
        """The ``segmentation`` entry of run.yaml: how the segments were found (traceability)."""
        out = {"method": "static-detector (Tedaldi 2014)", "threshold": self.threshold, "window_s": self.window_s,
               "min_pose_s": self.min_pose_s,
               "rest": {"start": self.rest.start, "end": self.rest.end, "given": self.rest.given,
                        "accel_std": self.rest.accel_std.tolist(), "gyro_std": self.rest.gyro_std.tolist()},
               "poses": len(self.poses), "rotations": len(self.rotations)}
        if self.swept:
            out["sweep_rms_residual"] = {float(k): v for k, v in self.swept.items()}
        return out


def detect_segments(t: np.ndarray, accel: np.ndarray, gyro: np.ndarray, *, rest_s: float | None = None,
                    window_s: float = DEFAULT_WINDOW_S, threshold: float | None = None,
                    min_pose_s: float = DEFAULT_MIN_POSE_S, sweep: bool = False,
                    gravity: float = 9.81) -> Detection:
    """Poses and rotations of a recording (module docstring). t: (N,) s; accel, gyro: (N,3) in any raw units.

    rest_s: length of the initial rest (s); None finds it (it must start the recording: the first window is
    the reference, the rest extends while the data stays within ``threshold`` of it). gravity (m/s^2) only
    scales the sweep's accelerometer fit.
    """
    t = np.asarray(t, float)
    accel = np.asarray(accel, float).reshape(-1, 3)
    gyro = np.asarray(gyro, float).reshape(-1, 3)
    if t.size < 3:
        raise SegmentationError(f"{t.size} samples: too few to find static intervals")
    if not window_s > 0 or not min_pose_s > 0:
        raise SegmentationError(f"window_s and min_pose_s must be > 0 s, got {window_s!r} and {min_pose_s!r}")
    if threshold is not None and not threshold > 1:
        raise SegmentationError(f"threshold must be > 1 (x the rest's noise power), got {threshold!r}")
    dt = float(np.median(np.diff(t)))
    n_win = max(3, int(round(window_s / dt)) | 1)  # odd: centred
    if t.size < 2 * n_win:
        raise SegmentationError(f"{t.size} samples are too few: the detector needs an initial rest of at least "
                                f"two windows ({2 * n_win} samples, {2 * n_win * dt:.3g} s)")
    k_main = DEFAULT_THRESHOLD if threshold is None else float(threshold)
    rest = _initial_rest(t, accel, gyro, rest_s, n_win, k_main, dt)
    _check_still(accel, gyro, t, rest)
    stat = _static_statistic(accel, gyro, rest, n_win)
    gaps = np.flatnonzero(np.diff(t) > GAP_SAMPLES * dt)  # sample i with a gap between i and i+1

    def segments_at(k: float) -> list[Segment]:
        return _segments(t, stat < k, gaps, min_pose_s)

    swept: dict[float, float | None] = {}
    if sweep and threshold is None:
        best = None
        for k in SWEEP_THRESHOLDS:
            segs = segments_at(k)
            means = [accel[_window(t, s)].mean(0) for s in segs if s.kind == "pose"]
            swept[k] = accel_fit_rms(np.array(means), gravity) if len(means) >= SWEEP_MIN_POSES else None
            if swept[k] is not None and (best is None or swept[k] < swept[best]):
                best = k
        if best is None:
            raise SegmentationError(f"threshold sweep: no threshold in {SWEEP_THRESHOLDS[0]:g}-"
                                    f"{SWEEP_THRESHOLDS[-1]:g} gives {SWEEP_MIN_POSES} poses; give --threshold")
        k_main = best
    return Detection(segments=segments_at(k_main), rest=rest, threshold=k_main, window_s=window_s,
                     min_pose_s=min_pose_s, swept=swept)


def _window(t: np.ndarray, seg: Segment) -> slice:
    return slice(int(np.searchsorted(t, seg.start, "left")), int(np.searchsorted(t, seg.end, "right")))


def _channel_floor(x: np.ndarray) -> np.ndarray:
    """Per channel, the variance of its quantisation (q^2/12, q its smallest step): a rest whose samples are all
    equal still gives a finite noise power."""
    d = np.abs(np.diff(x, axis=0))
    d[d == 0] = np.inf
    q = d.min(axis=0)
    return np.where(np.isfinite(q), q**2 / 12.0, 1e-30)


def _moving_stats(accel, gyro, accel_mean, gyro_mean, n_win):
    """Windowed accelerometer variance (summed over axes) and gyro mean square about ``gyro_mean``."""
    x = accel - accel_mean
    var_f = (uniform_filter1d(x**2, n_win, axis=0, mode="nearest")
             - uniform_filter1d(x, n_win, axis=0, mode="nearest")**2).sum(axis=1)
    ms_w = uniform_filter1d(((gyro - gyro_mean)**2).sum(axis=1), n_win, mode="nearest")
    return var_f, ms_w


def _rest_stats(t, accel, gyro, lo, hi, given):
    a, w = accel[lo:hi], gyro[lo:hi]
    return Rest(start=float(t[lo]), end=float(t[hi - 1]), accel_mean=a.mean(0), accel_std=a.std(0),
                gyro_mean=w.mean(0), gyro_std=w.std(0), given=given)


def _static_statistic(accel, gyro, rest: Rest, n_win) -> np.ndarray:
    power_f = np.sum(np.maximum(rest.accel_std**2, _channel_floor(accel)))
    power_w = np.sum(np.maximum(rest.gyro_std**2, _channel_floor(gyro)))
    var_f, ms_w = _moving_stats(accel, gyro, rest.accel_mean, rest.gyro_mean, n_win)
    return np.maximum(var_f / power_f, ms_w / power_w)


def _initial_rest(t, accel, gyro, rest_s, n_win, k, dt) -> Rest:
    if rest_s is not None:
        if not rest_s > 0:
            raise SegmentationError(f"the initial rest must be > 0 s long, got {rest_s!r}")
        hi = int(np.searchsorted(t, t[0] + rest_s, "right"))
        if hi < n_win:
            raise SegmentationError(f"an initial rest of {rest_s:g} s holds {hi} samples, fewer than one window "
                                    f"({n_win} samples); give a longer --rest")
        if t[hi - 1] - t[0] < 0.9 * rest_s - dt:
            raise SegmentationError(f"the recording is {t[-1] - t[0]:.3g} s long, shorter than the initial rest "
                                    f"of {rest_s:g} s")
        return _rest_stats(t, accel, gyro, 0, hi, True)
    # The first window is the reference; the rest extends while the data stays static against it; its noise is
    # then re-measured over the whole rest (less the half window at its end, where motion begins).
    lo, hi = 0, n_win
    for _ in range(3):
        ref = _rest_stats(t, accel, gyro, lo, hi, False)
        moving = np.flatnonzero(_static_statistic(accel, gyro, ref, n_win) >= k)
        new_hi = int(moving[0]) if moving.size else t.size
        if new_hi == hi:
            break
        hi = max(n_win, new_hi)
    if hi < 2 * n_win:
        raise SegmentationError(f"the recording does not start with a rest of at least {2 * n_win * dt:.3g} s "
                                f"(found {hi * dt:.3g} s); the detector takes its thresholds from the initial "
                                "rest: give its length (--rest SECONDS) or record a rest first")
    return _rest_stats(t, accel, gyro, lo, hi, False)


def _check_still(accel, gyro, t, rest: Rest) -> None:
    """Refuse a "rest" that moves: noise changes from sample to sample (var(diff) = 2 var for white noise), a slow
    motion hardly does; a rest that moves would make every later motion look like rest."""
    sl = slice(int(np.searchsorted(t, rest.start)), int(np.searchsorted(t, rest.end, "right")))
    for name, x in (("accelerometer", accel[sl]), ("gyro", gyro[sl])):
        var = x.var(axis=0).sum()
        if var > 0 and np.diff(x, axis=0).var(axis=0).sum() / (2 * var) < STILLNESS_MIN:
            raise SegmentationError(f"the initial rest ({rest.start:.3g}-{rest.end:.3g} s) is not still: its "
                                    f"{name} changes smoothly, not like noise; the detector takes its thresholds "
                                    "from a rest: record one first, or give its length (--rest SECONDS)")


def _segments(t, static, gaps, min_pose_s) -> list[Segment]:
    static = static.copy()
    static[gaps] = False  # a pose never spans a gap in time; and its last sample before a gap is cut off
    edges = np.diff(np.concatenate(([0], static.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1  # inclusive sample indices
    keep = (t[ends] - t[starts]) >= min_pose_s
    starts, ends = starts[keep], ends[keep]
    out: list[Segment] = []
    for j, (a, b) in enumerate(zip(starts, ends)):
        if j and not np.any((gaps >= ends[j - 1]) & (gaps < a)):
            out.append(Segment(None, "rotation", float(t[ends[j - 1]]), float(t[a])))
        out.append(Segment(None, "pose", float(t[a]), float(t[b])))
    return out


# ------------------------------------------------------------------------------- the sweep's accelerometer fit
def accel_fit_rms(means: np.ndarray, gravity: float) -> float:
    """RMS of |S (f'_i - b)| - g over pose means f'_i (raw units) after the fit of S (upper triangular) and b
    (Tedaldi 2014 eq. 10, the accelerometer cost), m/s^2. The start is the algebraic ellipsoid fit."""
    from scipy.optimize import least_squares

    means = np.asarray(means, float)
    scale = float(np.median(np.linalg.norm(means - means.mean(0), axis=1))) or 1.0
    x = (means - means.mean(0)) / scale  # conditioned for the algebraic fit

    # x^T A x + p^T x = 1, A symmetric: linear least squares in (A, p)
    design = np.column_stack([x[:, 0]**2, x[:, 1]**2, x[:, 2]**2, 2 * x[:, 0] * x[:, 1], 2 * x[:, 0] * x[:, 2],
                              2 * x[:, 1] * x[:, 2], x])
    coef = np.linalg.lstsq(design, np.ones(len(x)), rcond=None)[0]
    A = np.array([[coef[0], coef[3], coef[4]], [coef[3], coef[1], coef[5]], [coef[4], coef[5], coef[2]]])
    try:
        centre = -0.5 * np.linalg.solve(A, coef[6:])
        L = np.linalg.cholesky(A / (1.0 + centre @ A @ centre)).T  # upper triangular, |L (x - c)| = 1
        S0, b0 = L * gravity / scale, means.mean(0) + scale * centre
    except np.linalg.LinAlgError:  # not an ellipsoid yet: start from a sphere about the mean
        S0, b0 = np.eye(3) * gravity / scale, means.mean(0)
    iu = np.triu_indices(3)

    def residual(p):
        S = np.zeros((3, 3))
        S[iu] = p[:6]
        return np.linalg.norm((means - p[6:]) @ S.T, axis=1) - gravity

    fit = least_squares(residual, np.concatenate([S0[iu], b0]), x_scale="jac")
    return float(np.sqrt(np.mean(fit.fun**2)))
