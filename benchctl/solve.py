"""Solving a recording into a calibration: the method pipeline that ``benchctl solve`` and the runner share.

Methods: ``fft`` (spectral, closed form), ``ekf`` (generalized Kalman filter), ``mle`` (maximum likelihood,
started from the FFT solution unless ``--init`` says otherwise), ``multipos`` (static poses and the motions
between them, any bench) and ``auto``: FFT, then maximum likelihood, when the recording is the turntable protocol
(stops and spins of at least two revolutions about a horizontal shaft); ``multipos`` otherwise
(:func:`turntable_misfit` says why), and the result says which it used (``extra.pipeline``).
"""

from __future__ import annotations

import numpy as np

from benchctl.calib.model import Calibration

METHODS = ("auto", "fft", "ekf", "mle", "multipos")


class SolveError(RuntimeError):
    """A solver could not produce a result (not observable, diverged); the message says what to try."""


def solve_recording(recording, method: str = "auto", gauge: str = "symmetric", init: str | Calibration = "auto",
                    lever_arm: bool | str = "auto", noise: tuple[float, float] | None = None) -> Calibration:
    """Calibrate one recording. ``init``: 'nominal', 'fft', 'auto' (the method's own default) or a Calibration.
    ``noise``: (sigma_f m/s^2, sigma_w rad/s) white noise per sample for the EKF (default: from the stops)."""
    from benchctl.calib.fft import solve_fft

    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    misfit = turntable_misfit(recording) if method == "auto" else None
    if method == "multipos" or misfit:
        from benchctl.calib.multipos import solve_multipos

        cal = solve_multipos(recording, gauge=gauge)
        cal.extra["pipeline"] = f"multipos ({misfit})" if misfit else "multipos"
    elif method == "fft":
        cal = solve_fft(recording, gauge=gauge, lever_arm=lever_arm)
    elif method == "ekf":
        from benchctl.calib.ekf import solve_ekf

        start = solve_fft(recording, lever_arm=False) if init == "fft" else (
            init if isinstance(init, Calibration) else None)
        cal = solve_ekf(recording, gauge=gauge, init=start, lever_arm=bool(lever_arm is True), noise=noise)
    else:  # mle, auto
        from benchctl.calib.fft import NotObservable as FftRefused
        from benchctl.calib.mle import solve_mle

        pipeline = "fft -> mle"
        if isinstance(init, Calibration):
            start, pipeline = init, "given start -> mle"
        elif init == "nominal":
            start, pipeline = None, "nominal start -> mle"
        else:
            try:
                start = solve_fft(recording, lever_arm=lever_arm)
            except FftRefused as exc:
                # e.g. a stop that is not at rest: the ML fit (which converges from nominal values on these
                # plans) is still tried, and the result says so
                start, pipeline = None, f"fft refused ({exc}) -> mle from nominal start"
        cal = solve_mle(recording, init=start, gauge=gauge, lever_arm=lever_arm)
        cal.extra["pipeline"] = pipeline
    imu = recording.meta.get("imu") or {}
    cal.imu = {k: imu[k] for k in ("serial", "model") if k in imu}
    cal.source = {"run": str(recording.path), "created": recording.meta.get("created")}
    for key in ("procedure", "station", "operator", "software"):
        if key in recording.meta:
            cal.source[key] = recording.meta[key]
    return cal


def turntable_misfit(recording) -> str | None:
    """Why a recording is not the turntable protocol of the spectral solver (None when it is): pose or rotation
    segments, a vertical shaft, no spins, or a spin shorter than the two revolutions the spectral rate needs."""
    from benchctl.calib.experiment import as_experiment
    from benchctl.calib.fft import MIN_REVOLUTIONS

    exp = as_experiment(recording)
    other = sorted({s.kind for s in exp.segments} - {"stop", "spin"})
    if other:
        return f"{' and '.join(other)} segments"
    if exp.site.shaft != "horizontal":
        return f"{exp.site.shaft} shaft"
    spins = [s for s in exp.segments if s.kind == "spin"]
    if not spins:
        return "no spins"
    for s in spins:
        t = exp.t[s.samples]
        turns = abs(s.rate or 0.0) * (t[-1] - t[0]) / (2 * np.pi) if len(t) > 1 else 0.0
        if turns < MIN_REVOLUTIONS:
            return f"{s.describe()}: {turns:.2f} revolutions, fewer than {MIN_REVOLUTIONS:g}"
    return None


def trace_record(recording) -> dict:
    """The traceability fields of a recording's metadata, flattened for a report."""
    meta = recording.meta
    out = {"run": str(recording.path), "created": meta.get("created")}
    for key in ("imu", "station", "procedure", "operator", "software"):
        value = meta.get(key)
        if isinstance(value, dict):
            out.update({f"{key}.{k}": v for k, v in value.items()})
        elif value is not None:
            out[key] = value
    return out
