"""Solving a recording into a calibration: the method pipeline that ``benchctl solve`` and the runner share.

Methods: ``fft`` (spectral, closed form), ``ekf`` (generalized Kalman filter), ``mle`` (maximum likelihood,
started from the FFT solution unless ``--init`` says otherwise), ``multipos`` (static poses and the motions
between them, any bench) and ``auto``: FFT, then maximum likelihood, when the recording is the turntable protocol
(stops and spins of at least two revolutions about a horizontal shaft); ``multipos`` otherwise
(:func:`turntable_misfit` says why), and the result says which it used (``extra.pipeline``).

Every method runs between the same checks (benchctl.calib.sanity): clipped samples are left out and counted (a
segment ruined by clipping, or a spin beyond the gyro's range, is refused by name), data in the wrong units are
refused naming the likely unit, the stops' noise is analysed (benchctl.calib.noise: Allan deviation, drift
test) and goes into the result; a result that did not converge or whose residuals disagree with that noise is
refused (:class:`benchctl.calib.sanity.ResultRejected`), never returned.
"""

from __future__ import annotations

import copy

import numpy as np

from benchctl.calib.model import Calibration
from benchctl.errors import BenchctlError

METHODS = ("auto", "fft", "ekf", "mle", "multipos")
OPTION = {"auto": "auto", "on": True, "off": False, True: True, False: False}


class SolveError(BenchctlError, RuntimeError):
    """A solver could not produce a result (not observable, diverged); the message says what to try."""


class SharedWork:
    """What several solves of one recording share, each computed once: the sample screen, the noise analysis,
    the FFT features and every FFT solution (the runner solves ``auto``, whose start is the FFT, then ``fft``
    and ``ekf`` for comparison). Pass one instance to every :func:`solve_recording` of the same recording; a
    failure is kept and raised again to the next caller."""

    def __init__(self):
        self._memo: dict = {}

    def get(self, key, compute, fresh_copy: bool = False):
        if key not in self._memo:
            try:
                self._memo[key] = (compute(), None)
            except Exception as exc:  # noqa: BLE001 - the same refusal for the next method
                self._memo[key] = (None, exc)
        value, exc = self._memo[key]
        if exc is not None:
            raise exc
        return copy.deepcopy(value) if fresh_copy else value  # a Calibration is annotated by its caller


def solve_recording(recording, method: str = "auto", gauge: str = "symmetric", init: str | Calibration = "auto",
                    lever_arm: bool | str = "auto", noise: tuple[float, float] | None = None,
                    g_sensitivity: bool | str = "auto", drift: bool | str = "auto",
                    temperature: bool | str = "auto", warn=None, history=None,
                    shared: SharedWork | None = None) -> Calibration:
    """Calibrate one recording. ``init``: 'nominal', 'fft', 'auto' (the method's own default) or a Calibration.
    ``noise``: (sigma_f m/s^2, sigma_w rad/s) white noise per sample for the EKF (default: from the stops).
    g_sensitivity, drift, temperature: True, False or "auto" (the ML solver's tests, benchctl.calib.mle).
    ``warn``: called with a line for the console when the pipeline changes course (auto's fallback); the lines
    are also kept in ``extra.warnings``. ``history``: an ``ekf.EstimateHistory`` the EKF fills with its estimates
    over time (other methods: unused). ``shared``: the :class:`SharedWork` of other solves of this recording."""
    from benchctl.calib import sanity
    from benchctl.calib.fft import extract_features
    from benchctl.calib.fft import solve_fft as _solve_fft
    from benchctl.calib.noise import analyse_noise

    shared = shared if shared is not None else SharedWork()

    def solve_fft(rec, **kw):
        features = shared.get("features", lambda: extract_features(rec))
        return shared.get(("fft", tuple(sorted(kw.items()))), lambda: _solve_fft(rec, features=features, **kw),
                          fresh_copy=True)

    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    g_sensitivity, drift, temperature = (OPTION[x] for x in (g_sensitivity, drift, temperature))
    warnings: list[str] = []

    def note(line: str) -> None:
        warnings.append(line)
        if warn is not None:
            warn(line)

    def screen():
        usable, clip_report = sanity.screen_clipping(recording)
        return usable, clip_report, sanity.without_samples(recording, usable)

    full = recording
    usable, clip_report, recording = shared.get("screen", screen)
    clip_report = copy.deepcopy(clip_report)  # it goes into this result's extra
    if clip_report["samples"]:
        note(f"{clip_report['samples']} clipped samples left out of the solve")
    sanity.check_units(recording)
    noise_analysis = shared.get("noise", lambda: analyse_noise(recording))
    misfit = turntable_misfit(recording) if method == "auto" else None
    if method == "multipos" or misfit:
        from benchctl.calib.multipos import solve_multipos

        # the noise at rest of a multi-position recording is its poses' (and stops'). The linear bias drift only
        # when asked for: the random-walk test flags both peers' sessions, where a linear drift is not what the
        # biases do (README, deviations)
        noise_analysis = shared.get("noise at rest", lambda: analyse_noise(recording, kinds=("stop", "pose")))
        cal = solve_multipos(recording, gauge=gauge, g_sensitivity=g_sensitivity, drift=drift is True)
        if noise_analysis is not None:  # raw data in any unit (imu_tk's counts): the noise section is SI
            noise_analysis = noise_analysis.calibrated(cal.S_f, cal.S_w)
        cal.extra["pipeline"] = f"multipos ({misfit})" if misfit else "multipos"
    elif method == "fft":
        from benchctl.calib.mle import drift_intensities

        cal = solve_fft(recording, gauge=gauge, lever_arm=lever_arm, g_sensitivity=g_sensitivity,
                        drift=drift_intensities(noise_analysis, drift))
    elif method == "ekf":
        from benchctl.calib.ekf import solve_ekf
        from benchctl.calib.mle import drift_intensities

        sanity.check_motion(recording)
        if not usable.all():
            raise sanity.InputError(f"{full.path}: {clip_report['samples']} clipped samples: the Kalman filter "
                                    "integrates the gyros through every mounting and cannot leave them out; use "
                                    "--method mle")
        # the sensor-error model as the ML solver chooses it: drift from the stops' random-walk test, G by the
        # likelihood-ratio test at level 0.1 % (on the spectral features, whose FFT runs in a fraction of the
        # filter's time; the filter's own innovations cannot compare two models)
        q_drift = drift_intensities(noise_analysis, drift)
        fft_start, g_test = None, None
        if g_sensitivity == "auto" or init == "fft":
            from benchctl.calib.fft import NotObservable as FftRefused

            try:
                fft_start = solve_fft(recording, lever_arm=False, g_sensitivity=g_sensitivity, drift=q_drift)
                g_test = fft_start.extra.get("g_sensitivity_test")
            except FftRefused as exc:
                if init == "fft":
                    raise
                note(f"ekf: the FFT refused this recording ({exc}), so its test cannot choose G: the filter runs "
                     "without G (--g-sensitivity on to estimate it)")
        use_g = bool(g_test["added"]) if g_sensitivity == "auto" and g_test else g_sensitivity is True
        start = fft_start if init == "fft" else (init if isinstance(init, Calibration) else None)
        cal = solve_ekf(recording, gauge=gauge, init=start, lever_arm=bool(lever_arm is True), noise=noise,
                        g_sensitivity=use_g, drift=q_drift, history=history)
        if g_test is not None:
            cal.extra["g_sensitivity_test"] = {**g_test, "by": "fft features"}
    else:  # mle, auto
        from benchctl.calib.fft import NotObservable as FftRefused
        from benchctl.calib.mle import solve_mle

        pipeline = "fft -> mle"
        fft_refusal = None
        if isinstance(init, Calibration):
            start, pipeline = init, "given start -> mle"
        elif init == "nominal":
            start, pipeline = None, "nominal start -> mle"
        else:
            try:
                start = solve_fft(recording, lever_arm=lever_arm)
            except FftRefused as exc:
                # e.g. a stop that is not at rest: the ML fit (which converges from nominal values on these
                # plans) is still tried, and the console and the result say so
                start, pipeline, fft_refusal = None, f"fft refused ({exc}) -> mle from nominal start", exc
                note(f"{method}: the FFT refused this recording ({exc}); falling back to maximum likelihood "
                     "from the nominal start")
        try:
            cal = solve_mle(recording, init=start, gauge=gauge, lever_arm=lever_arm, g_sensitivity=g_sensitivity,
                            drift=drift, temperature=temperature, noise_analysis=noise_analysis)
            cal.extra["result_check"] = sanity.check_result(cal, noise_analysis)
        except (ValueError, RuntimeError) as exc:
            if fft_refusal is None:
                raise
            raise SolveError(f"{method}: the FFT refused the recording ({fft_refusal}) and the fallback, maximum "
                             f"likelihood from the nominal start, failed too: {exc}") from None
        cal.extra["pipeline"] = pipeline
    if "result_check" not in cal.extra:  # multipos judges itself against its poses (calib.multipos.check_result)
        cal.extra["result_check"] = sanity.check_result(cal, noise_analysis)
    if noise_analysis is not None:
        cal.noise = noise_analysis.to_dict()
        if cal.extra.get("gyroscope_calibrated") is False:  # no gyro scale: its noise has no SI figure to give
            del cal.noise["gyroscope"]
            cal.noise["source"] += "; gyroscope: not calibrated, so no noise figures in rad/s"
    cal.extra["clipping"] = clip_report
    if warnings:
        cal.extra["warnings"] = warnings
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
    from benchctl.calib.experiment import MIN_REVOLUTIONS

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
