"""What every solve checks before and after it runs: clipped samples, units, motion, and a result that never lies.

Before a solve (the recording):
- **Clipping.** A sample enters no solve when the IMU flags it clipped (MTi status word bits 8..13: accelerometer
  x, y, z, gyro x, y, z; protocols.md 1.7, the same bits on CAN; bits 14..16 are the magnetometer's and bit 19
  is read differently by different headers, so neither is used) or when a channel reads at the configured
  range (``imu.range: {accelerometer_m_s2, gyroscope_rad_s}`` in run.yaml; at the range means
  |y| >= (1 - RANGE_MARGIN) range) or, with neither, when a channel is held at its own extreme value for at
  least SATURATION_RUN consecutive samples (a saturated output repeats its full-scale code; a noisy signal
  never repeats its extreme exactly). The clipped samples are counted per segment and left out; a segment with
  more than RUINED_FRACTION of its samples clipped is refused by name (what is left would be a selection of the
  samples below the range, biased), and a spin commanded faster than the gyro's range, or whose gyro clips
  (the spin is beyond the gyro's range), is refused for that.
- **Units.** |f| at rest (the stops' median; the spins' when there are none) must lie within UNIT_BAND of the
  site's gravity and each spin's mean |w'| within RATE_BAND of its commanded rate; outside, the error names the
  likely unit (g, mg, deg/s, rpm) or says the IMU did not turn.

After a solve (the result), :func:`check_result`:
- the fit converged (ML: its Levenberg-Marquardt decrement test; FFT: the polish's least squares);
- its residuals match the noise the stops show: per channel, the fit's residual RMS over the noise per
  sample at rest (first differences of the stops) must not exceed RESIDUAL_RATIO_MAX = 1.5 (a misfit adding
  more than 1.25 times the noise's own variance); for the EKF, whose residuals are its innovations, the
  normalised innovation squared per degree of freedom must not exceed RESIDUAL_RATIO_MAX^2. A result that
  fails is never written: :class:`ResultRejected` says what and by how much.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from benchctl.errors import BenchctlError, InputError

CLIP_BITS = 0x3F << 8  # accelerometer x y z (8-10), gyro x y z (11-13)
RANGE_MARGIN = 1e-3
RUINED_FRACTION = 0.1
SATURATION_RUN = 10  # consecutive samples at a channel's extreme value: a saturated output
UNIT_BAND = 0.15  # |f| at rest within 15 % of g (scale errors are ~1 %)
RATE_BAND = (0.5, 2.0)  # mean |w'| of a spin against its commanded rate
RESIDUAL_RATIO_MAX = 1.5
DEG = 180.0 / np.pi


class ResultRejected(BenchctlError, RuntimeError):
    """A solver's result that did not converge or whose residuals disagree with the noise: never written."""


def _where(i, seg) -> str:
    rate = f" at {seg.rate:g} rad/s" if getattr(seg, "rate", None) is not None else ""
    return f"segment {i + 1} (mounting {seg.mounting}, {seg.kind}{rate}, {seg.start:g}-{seg.end:g} s)"


def imu_range(recording) -> tuple[float | None, float | None]:
    """(accelerometer m/s^2, gyro rad/s) measurement range from run.yaml ``imu.range``, None where not given."""
    rng = ((getattr(recording, "meta", None) or {}).get("imu") or {}).get("range") or {}
    out = []
    for key in ("accelerometer_m_s2", "gyroscope_rad_s"):
        v = rng.get(key)
        out.append(float(v) if isinstance(v, (int, float)) and v > 0 else None)
    return out[0], out[1]


def clipped_channels(recording) -> np.ndarray:
    """(N, 6) bool: each channel flagged clipped by the status word or at the configured range."""
    accel, gyro = np.asarray(recording.accel), np.asarray(recording.gyro)
    out = np.zeros((len(accel), 6), bool)
    extra = getattr(recording, "extra", None) or {}
    status = extra.get("status") if isinstance(extra, dict) else None
    if status is not None:
        st = np.asarray(status)
        st = np.where(st < 0, 0, st).astype(np.int64)  # -1: no status word for the sample
        out |= ((st[:, None] >> (8 + np.arange(6))) & 1).astype(bool)
    for y, limit, c in zip((accel, gyro), imu_range(recording), (0, 3)):
        if limit is not None:
            out[:, c:c + 3] |= np.abs(y) >= (1.0 - RANGE_MARGIN) * limit
    if not out.any():
        out |= held_at_extreme(np.hstack([accel, gyro]))
    return out


def held_at_extreme(y: np.ndarray, run: int = SATURATION_RUN) -> np.ndarray:
    """(N, k) bool: the samples of each channel equal to its extreme |value| where that value is held for at least
    ``run`` consecutive samples (an output saturated at a range nobody configured)."""
    a = np.abs(np.asarray(y, float))
    out = np.zeros(a.shape, bool)
    if len(a) < run:
        return out
    at = (a == a.max(axis=0)) & (a.max(axis=0) > 0)
    kernel = np.ones(run)
    for c in np.flatnonzero(at.sum(axis=0) >= run):
        runs = np.convolve(at[:, c], kernel, "valid") >= run  # a window of `run` samples all at the extreme
        if runs.any():
            out[:, c] = at[:, c]
    return out


def screen_clipping(recording) -> tuple[np.ndarray, dict]:
    """(usable mask per sample, report) after refusing what clipping ruined (module docstring)."""
    _, gyro_range = imu_range(recording)
    if gyro_range is not None:
        for i, seg in enumerate(recording.segments):
            if seg.kind == "spin" and seg.rate is not None and abs(seg.rate) >= gyro_range:
                raise InputError(f"{_where(i, seg)}: the spin is faster than the gyroscope's range "
                                 f"({abs(seg.rate):g} rad/s against {gyro_range:g} rad/s): every sample is clipped; "
                                 "spin slower or configure a wider range")
    chans = clipped_channels(recording)
    clipped = chans.any(axis=1)
    report = {"samples": int(clipped.sum()), "segments": []}
    names = ["accelerometer x", "accelerometer y", "accelerometer z", "gyroscope x", "gyroscope y", "gyroscope z"]
    for i, seg in enumerate(recording.segments):
        sl = recording.segment_samples(seg)
        n = sl.stop - sl.start
        c = int(clipped[sl].sum())
        if not c:
            continue
        which = [names[j] for j in np.flatnonzero(chans[sl].any(axis=0))]
        report["segments"].append({"segment": i + 1, "mounting": seg.mounting, "kind": seg.kind, "clipped": c,
                                   "samples": n, "channels": which})
        gyro_clipped = int(chans[sl, 3:].any(axis=1).sum())
        if seg.kind == "spin" and gyro_clipped > RUINED_FRACTION * n:
            gyros = ", ".join(w for w in which if w.startswith("gyro"))
            raise InputError(f"{_where(i, seg)}: the spin is beyond the gyroscope's range: {gyro_clipped} of {n} "
                             f"samples clipped ({gyros} at the range, held at its extreme or flagged by the IMU); "
                             "spin slower or use a wider range")
        if c > RUINED_FRACTION * n:
            raise InputError(f"{_where(i, seg)}: {c} of {n} samples clipped ({', '.join(which)} at the range "
                             f"or flagged by the IMU); the segment is ruined (more than {RUINED_FRACTION:.0%}): "
                             "record it again slower or with a wider range")
    return ~clipped, report


def without_samples(recording, usable: np.ndarray):
    """The recording without the samples where ``usable`` is False (a copy; segments keep their times)."""
    if usable.all():
        return recording
    extra = {k: np.asarray(v)[usable] for k, v in (recording.extra or {}).items()
             if np.shape(v)[:1] == usable.shape}
    return replace(recording, t=recording.t[usable], accel=recording.accel[usable], gyro=recording.gyro[usable],
                   extra=extra)


# ----------------------------------------------------------------------------------------------- units
def check_units(recording) -> None:
    """Refuse data in the wrong units by name (module docstring)."""
    g = float(recording.site.gravity)
    stops = [recording.segment_samples(s) for s in recording.segments if s.kind == "stop"]
    spins = [(i, s, recording.segment_samples(s)) for i, s in enumerate(recording.segments) if s.kind == "spin"]
    pick = stops or [sl for _, _, sl in spins]
    if pick:
        f = np.concatenate([recording.accel[sl] for sl in pick])
        if len(f):
            norm = float(np.median(np.linalg.norm(f, axis=1)))
            if abs(norm / g - 1.0) > UNIT_BAND:
                where = "at rest (the stops)" if stops else "during the spins"
                likely = ""
                for unit, value in (("g", 1.0), ("mg", 1000.0), ("ft/s^2", g / 0.3048)):
                    if abs(norm / value - 1.0) < UNIT_BAND:
                        likely = f": it looks like the accelerometer is in {unit}; convert it to m/s^2"
                        break
                raise InputError(f"{recording.path}: imu.csv ax, ay, az: |f| {where} is {norm:.4g} where the site's "
                                 f"gravity is {g:g} m/s^2{likely or ': expected raw specific force in m/s^2'}")
    for i, seg, sl in spins:
        if sl.stop - sl.start < 3 or seg.rate is None:
            continue
        rate = float(np.linalg.norm(recording.gyro[sl].mean(axis=0)))
        ratio = rate / abs(seg.rate)
        if RATE_BAND[0] <= ratio <= RATE_BAND[1]:
            continue
        if abs(ratio / DEG - 1.0) < UNIT_BAND:
            hint = "it looks like the gyro is in deg/s; convert it to rad/s"
        elif abs(ratio / (60 / (2 * np.pi)) - 1.0) < UNIT_BAND:
            hint = "it looks like the gyro is in rpm; convert it to rad/s"
        elif ratio < 0.1:
            hint = "the IMU did not turn with the table (no motion in the gyros): check the segment times and the " \
                   "recording"
        else:
            hint = "expected the raw rate in rad/s near the commanded rate"
        raise InputError(f"{recording.path}: imu.csv gx, gy, gz: {_where(i, seg)} shows a mean rate of {rate:.4g} "
                         f"against the commanded {abs(seg.rate):g} rad/s: {hint}")


def check_motion(recording) -> None:
    """The EKF needs rotation: refuse a recording without spins (the filter would return its prior)."""
    if not any(s.kind == "spin" for s in recording.segments):
        raise InputError(f"{recording.path}: the recording has no spin: the Kalman filter needs the IMU turning on "
                         "the table (with stops only it would return its prior as the result)")


# ----------------------------------------------------------------------------------------------- result
def check_result(cal, noise) -> dict:
    """Refuse a result that did not converge or whose residuals disagree with the noise at rest (module
    docstring); returns the figures of the test (kept in ``extra.result_check``)."""
    extra = cal.extra or {}
    if extra.get("converged") is False:
        raise ResultRejected(f"{cal.method}: the fit did not converge ({extra.get('iterations', '?')} iterations); "
                             "no calibration written: check the segments and the units, or try another method")
    out = {"test": f"residual RMS / white noise at rest <= {RESIDUAL_RATIO_MAX:g} per channel"}
    if cal.method == "ekf":
        nis = float(extra.get("nis_per_dof", np.nan))
        out.update(test=f"NIS per degree of freedom <= {RESIDUAL_RATIO_MAX ** 2:g}", nis_per_dof=nis)
        if not nis <= RESIDUAL_RATIO_MAX**2:
            raise ResultRejected(f"ekf: normalised innovations {nis:.3g} per degree of freedom (bound "
                                 f"{RESIDUAL_RATIO_MAX ** 2:g}): the model does not fit the data; no calibration written")
        return out
    resid = _residual_sigma(cal)
    if resid is None or noise is None:
        out["note"] = "no stops to compare with" if noise is None else "no residuals reported"
        return out
    ratio = resid / noise.sigma
    out["ratio"] = ratio.tolist()
    worst = int(np.argmax(ratio))
    if ratio[worst] > RESIDUAL_RATIO_MAX:
        names = ["accelerometer x", "accelerometer y", "accelerometer z", "gyroscope x", "gyroscope y", "gyroscope z"]
        raise ResultRejected(
            f"{cal.method}: the residuals do not match the noise the stops show ({names[worst]}: residual RMS "
            f"{resid[worst]:.3g} against {noise.sigma[worst]:.3g} at rest, {ratio[worst]:.2f}x; bound "
            f"{RESIDUAL_RATIO_MAX:g}x): the model does not fit this recording; no calibration written")
    return out


def _residual_sigma(cal) -> np.ndarray | None:
    extra = cal.extra or {}
    ns = extra.get("noise_std")
    if isinstance(ns, dict) and "accelerometer_m_s2" in ns:
        return np.concatenate([np.asarray(ns["accelerometer_m_s2"], float), np.asarray(ns["gyroscope_rad_s"], float)])
    if "residual_std" in extra:
        return np.asarray(extra["residual_std"], float)
    return None
