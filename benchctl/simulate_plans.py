"""Simulating plans without a horizontal turntable (``sim.multipos``) into an in-memory recording and its truth.

Plans: ``multipos`` (an initial rest, then dozens of static poses reached by hand-like rotations about varying
axes), ``ferraris`` (six poses +-x, +-y, +-z and three 360 deg rotations about the vertical, sectioned as imucal
does) and ``vertical-table`` (a table spinning about the vertical: stops and spins of 1.25 revolutions per
mounting, with the table's angle feedback). The sensor error model is ``sim.physics``'s; ``units: counts``
turns the raw outputs into integer-like counts around an offset (as imu_tk's data), so the calibration maps
counts to SI.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from benchctl import __version__
from benchctl.calib.model import truth_calibration
from benchctl.recording import Recording, Segment, Site as RecordingSite, utc_now_iso
from sim import multipos as motion
from sim import physics

PLANS = ("multipos", "ferraris", "vertical-table")
COUNTS_PER_M_S2 = 400.0  # raw counts per m/s^2 and per rad/s of the 'counts' units, about an offset
COUNTS_PER_RAD_S = 6000.0
COUNTS_OFFSET = 32768.0


def simulate_plan(plan: str, seed: int = 1, grade: str = "mems", sigma_f: float = 1e-2, sigma_w: float = 1e-3,
                  earth_rate: bool = False, n_poses: int = 30, sample_rate_hz: float = 100.0,
                  units: str = "si", g_sensitivity: float = 0.0, table_feedback: bool = True,
                  noise: bool = True, errors: physics.SensorErrors | None = None, plan_seed: int | None = None,
                  **plan_options):
    """(recording in memory, truth Calibration in the symmetric gauge) for one simulated plan.

    sigma_f, sigma_w: white noise per sample (m/s^2, rad/s); g_sensitivity: 1-sigma of each G entry
    ((rad/s)/(m/s^2)), zero for none; units: 'si' or 'counts' (module docstring); plan_options: passed to the
    plan (e.g. pose_s, move_s of ``sim.multipos.multiposition_plan``)."""
    if plan not in PLANS:
        raise ValueError(f"plan must be one of {', '.join(PLANS)}, got {plan!r}")
    if units not in ("si", "counts"):
        raise ValueError(f"units must be 'si' or 'counts', got {units!r}")
    rng = np.random.default_rng(seed)
    site = physics.Site(earth_rate=earth_rate)
    if errors is None:
        errors = physics.SensorErrors.random(rng, grade)
    errors = replace(errors, sigma_f=sigma_f, sigma_w=sigma_w)
    G = g_sensitivity * rng.standard_normal((3, 3)) if g_sensitivity else np.zeros((3, 3))
    if hasattr(errors, "G") and g_sensitivity:
        errors = replace(errors, G=G)
    if plan == "multipos":
        geometry = None if plan_seed is None else np.random.default_rng(plan_seed)
        run = motion.multiposition_plan(errors, site, rng, n_poses=n_poses, sample_rate_hz=sample_rate_hz,
                                        noise=noise, G=G, geometry_rng=geometry, **plan_options)
    elif plan == "ferraris":
        run = motion.ferraris_plan(errors, site, rng, sample_rate_hz=sample_rate_hz, noise=noise, G=G, **plan_options)
    elif "procedure" in plan_options:  # a vertical-shaft procedure's own steps (its bound: multipos_crlb)
        run = motion.vertical_table_steps(errors, site, rng, procedure_steps(plan_options.pop("procedure")),
                                          sample_rate_hz=sample_rate_hz, noise=noise, G=G, **plan_options)
    else:
        run = motion.vertical_table_plan(errors, site, rng, sample_rate_hz=sample_rate_hz,
                                         table_feedback=table_feedback, noise=noise, G=G, **plan_options)
    S_f, b_f, S_w, b_w = errors.S_f, errors.b_f, errors.S_w, errors.b_w
    accel, gyro = run.accel, run.gyro
    if units == "counts":  # y_counts = k y + offset; the calibration from counts: S / k, b - S offset / k
        accel = COUNTS_PER_M_S2 * accel + COUNTS_OFFSET
        gyro = COUNTS_PER_RAD_S * gyro + COUNTS_OFFSET
        b_f = b_f - S_f @ np.full(3, COUNTS_OFFSET / COUNTS_PER_M_S2)
        b_w = b_w - S_w @ np.full(3, COUNTS_OFFSET / COUNTS_PER_RAD_S)
        S_f, S_w = S_f / COUNTS_PER_M_S2, S_w / COUNTS_PER_RAD_S
    shaft = "vertical" if plan == "vertical-table" else "horizontal"
    meta = {
        "format": "benchctl-recording/1", "created": utc_now_iso(),
        "procedure": {"name": f"simulated {plan} plan"},
        "station": {"id": "sim-batch", "imu": "physics", "table": "physics" if shaft == "vertical" else "hand"},
        "imu": {"serial": f"SIM-{seed:04d}", "model": f"simulated {grade} IMU"},
        "software": {"benchctl": __version__}, "sample_rate_hz": float(sample_rate_hz),
        "site": {"gravity": site.gravity_m_s2, "latitude_deg": site.latitude_deg,
                 "shaft_azimuth_deg": site.shaft_azimuth_deg, "earth_rate": bool(earth_rate), "shaft": shaft},
        "simulation": {"plan": plan, "seed": seed, "grade": grade, "sigma_f": sigma_f, "sigma_w": sigma_w,
                       "units": units, "g_sensitivity": g_sensitivity},
    }
    segments = [Segment(mounting=s.get("mounting"), kind=s["kind"], start=s["start"], end=s["end"],
                        rate=s.get("rate"), angle=s.get("angle"), axis=s.get("axis")) for s in run.segments]
    recording = Recording(path=Path("<memory>"), meta=meta, t=run.t, accel=accel, gyro=gyro, extra={},
                          segments=segments, sample_rate_hz=float(sample_rate_hz),
                          site=RecordingSite(gravity=site.gravity_m_s2, latitude_deg=site.latitude_deg,
                                             shaft_azimuth_deg=site.shaft_azimuth_deg, earth_rate=earth_rate,
                                             shaft=shaft),
                          table=run.table)
    truth = truth_calibration(S_f, b_f, S_w, b_w, G=G if g_sensitivity else None, imu={"serial": meta["imu"]["serial"]},
                              source={"simulation": meta["simulation"], "created": meta["created"]})
    truth.extra = {"sigma_f": sigma_f, "sigma_w": sigma_w}
    return recording, truth


def procedure_steps(procedure) -> list:
    """A procedure's mountings as ``sim.multipos.vertical_table_steps`` takes them: (axis up, step dicts)."""
    return [(m.axis, [{"kind": "spin" if hasattr(st, "rate_rad_s") else "stop", "duration_s": st.duration_s,
                       "settle_s": st.settle_s, "rate_rad_s": getattr(st, "rate_rad_s", 0.0),
                       "accel_rad_s2": getattr(st, "accel_rad_s2", None)} for st in m.steps])
            for m in procedure.mountings]


def monte_carlo_trial(plan: str, seed: int, g_sensitivity: bool = False, **simulate_options) -> dict:
    """One Monte Carlo trial of the multi-position solver on a simulated plan: the gauge-free errors
    (``model.parameter_errors``), the errors in the reported sigma (``model.normalised_errors``) and the
    bound of the same model at the truth with the true noise (J1-J3)."""
    from benchctl.calib.model import normalised_errors, parameter_errors
    from benchctl.calib.multipos import solve_multipos
    from benchctl.calib.multipos_crlb import bound

    recording, truth = simulate_plan(plan, seed=seed, **simulate_options)
    cal, prep = solve_multipos(recording, g_sensitivity=g_sensitivity, details=True)
    sigma = (truth.extra["sigma_f"], truth.extra["sigma_w"])
    if simulate_options.get("units") == "counts":
        sigma = (sigma[0] * COUNTS_PER_M_S2, sigma[1] * COUNTS_PER_RAD_S)
    crlb = bound(recording, truth, sigma=sigma, prep=prep)
    return {"errors": parameter_errors(cal, truth), "z": normalised_errors(cal, truth), "crlb": crlb.J,
            "calibration": cal, "truth": truth}


def monte_carlo_summary(trials: list[dict], error_factor: float = 1.0) -> dict:
    """J1-J3 over the trials against the plan's bound (the root mean square of the trials' bounds), and the RMS
    of the errors in their own sigma pooled over the trials; ``error_factor`` multiplies every error (a check
    that a worse solver would fail)."""
    from benchctl.calib.model import j_metrics

    errors = [{tri: {k: error_factor * v for k, v in e.items()} for tri, e in t["errors"].items()} for t in trials]
    J = j_metrics(errors)
    ratio = {tri: {j: J[tri][j] / np.sqrt(np.mean([t["crlb"][tri][j] ** 2 for t in trials])) for j in J[tri]}
             for tri in J}
    z = error_factor * np.concatenate([t["z"] for t in trials])
    return {"J": J, "ratio": ratio, "z_rms": float(np.sqrt(np.mean(z**2))), "n_z": int(z.size)}
