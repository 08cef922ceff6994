"""Simulating a procedure through the truth model (``sim.physics``) into an in-memory recording and its truth.

The plan is the procedure's own (mountings, stops, spins, ramps, settle times, sample rate); the truth is drawn
for a sensor grade from the seed, so the same seed gives the same recording.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from benchctl import __version__
from benchctl.calib.model import truth_calibration
from benchctl.procedure import ProcedureError, SpinStep, StopStep
from benchctl.recording import Recording, Segment, Site as RecordingSite, utc_now_iso
from sim import physics


# 1-sigma spread of the bias temperature coefficients by grade: accelerometer m/s^2/K, gyro rad/s/K
# (consumer MEMS: ~0.1 mg/K and ~0.01 deg/s/K; tactical: ten times less)
TEMP_COEFF = {"mems": (1e-3, 2e-4), "tactical": (1e-4, 2e-5)}


def plan_from_procedure(procedure) -> list[physics.MountingPlan]:
    plans = []
    for i, m in enumerate(procedure.mountings, start=1):
        if m.axis is None:
            raise ProcedureError(f"{procedure.path}: mountings[{i - 1}].axis: the simulator needs the nominal "
                                 "axis along the shaft (+x ... -z)")
        steps = []
        for step in m.steps:
            if isinstance(step, StopStep):
                steps.append(physics.StopPlan(step.duration_s, step.settle_s))
            elif isinstance(step, SpinStep):
                steps.append(physics.SpinPlan(step.rate_rad_s, step.duration_s, step.accel_rad_s2, step.settle_s))
        plans.append(physics.MountingPlan(m.axis, tuple(steps)))
    return plans


def simulate_procedure(procedure, seed: int = 1, grade: str = "mems", earth_rate: bool = False,
                       tilt_deg: float = 0.0, lever_arm_m: float = 0.0, wobble_rad: float = 0.0,
                       sigma_f: float = 1e-3, sigma_w: float = 1e-3, fixture_deg: float = 2.0,
                       noise: bool = True, errors: physics.SensorErrors | None = None,
                       g_sensitivity: float = 0.0, bias_rw: tuple[float, float] = (0.0, 0.0),
                       self_heating_k: float = 0.0, temp_coeff: tuple[float, float] | None = None,
                       accel_range: float | None = None, gyro_range: float | None = None):
    """(recording in memory, truth Calibration in the symmetric gauge) for one simulated run.

    Real sensor errors (issue 16): g_sensitivity X draws G entries ~ N(0, X) (rad/s)/(m/s^2); bias_rw: random
    walk of the accelerometer and gyro biases (m/s^2/sqrt(s), rad/s/sqrt(s)); self_heating_k: the IMU warms by
    this many K from power-on (time constant 300 s), with bias temperature coefficients ~ N(0, temp_coeff)
    (m/s^2/K, rad/s/K; default TEMP_COEFF for the grade); accel_range / gyro_range: measurement range (m/s^2,
    rad/s), saturating the output and setting the status word's clipping bits. These draws come from a stream
    of their own (seed, 16), so the ideal sensor's recording of a seed is unchanged. The truth's biases are the
    run's mean over the steady samples, at the mean temperature."""
    rng = np.random.default_rng(seed)
    extra_rng = np.random.default_rng([seed, 16])
    site_cfg = procedure.site
    site = physics.Site(gravity_m_s2=float(site_cfg.get("gravity", 9.81)),
                        latitude_deg=float(site_cfg.get("latitude_deg") or 0.0),
                        shaft_azimuth_deg=float(site_cfg.get("shaft_azimuth_deg") or 0.0),
                        tilt_rad=np.radians(tilt_deg), earth_rate=earth_rate)
    lever = lever_arm_m * _unit(rng.standard_normal(3)) if lever_arm_m else np.zeros(3)
    if errors is None:
        errors = physics.SensorErrors.random(rng, grade)
    errors = replace(errors, lever_arm_m=lever, sigma_f=sigma_f, sigma_w=sigma_w)
    if g_sensitivity:
        errors = replace(errors, G=g_sensitivity * extra_rng.standard_normal((3, 3)))
    if any(bias_rw):
        errors = replace(errors, bias_rw_f=float(bias_rw[0]), bias_rw_w=float(bias_rw[1]))
    if self_heating_k:
        kf, kw = temp_coeff if temp_coeff is not None else TEMP_COEFF[grade]
        errors = replace(errors, temp_coeff_f=kf * extra_rng.standard_normal(3),
                         temp_coeff_w=kw * extra_rng.standard_normal(3))
    errors = replace(errors, accel_range_m_s2=accel_range, gyro_range_rad_s=gyro_range)
    run = physics.simulate_plan(plan_from_procedure(procedure), errors, site, procedure.sample_rate_hz, rng,
                                wobble_rad=wobble_rad, fixture_sigma_deg=fixture_deg, noise=noise,
                                self_heating_k=self_heating_k)
    meta = {
        "format": "benchctl-recording/1",
        "created": utc_now_iso(),
        "procedure": {"name": procedure.name, "sha256": procedure.sha256},
        "station": {"id": "sim-batch", "imu": "physics", "table": "physics"},
        "imu": {"serial": f"SIM-{seed:04d}", "model": f"simulated {grade} IMU"},
        "software": {"benchctl": __version__},
        "sample_rate_hz": float(procedure.sample_rate_hz),
        "site": {"gravity": site.gravity_m_s2, "latitude_deg": site.latitude_deg,
                 "shaft_azimuth_deg": site.shaft_azimuth_deg, "earth_rate": bool(earth_rate)},
        "simulation": {"seed": seed, "grade": grade, "tilt_deg": tilt_deg, "lever_arm_m": lever_arm_m,
                       "wobble_rad": wobble_rad, "sigma_f": sigma_f, "sigma_w": sigma_w,
                       "g_sensitivity": g_sensitivity, "bias_rw": list(map(float, bias_rw)),
                       "self_heating_k": self_heating_k},
    }
    if accel_range or gyro_range:
        meta["imu"]["range"] = {k: float(v) for k, v in (("accelerometer_m_s2", accel_range),
                                                          ("gyroscope_rad_s", gyro_range)) if v}
    segments = [Segment(mounting=s["mounting"], kind=s["kind"], start=s["start"], end=s["end"],
                        rate=s.get("rate")) for s in run.segments]
    extra = {"temp": run.temperature}
    if run.status is not None:
        extra["status"] = run.status
    recording = Recording(path=Path("<memory>"), meta=meta, t=run.t, accel=run.accel, gyro=run.gyro,
                          extra=extra, segments=segments,
                          sample_rate_hz=float(procedure.sample_rate_hz),
                          site=RecordingSite(gravity=site.gravity_m_s2, latitude_deg=site.latitude_deg,
                                             shaft_azimuth_deg=site.shaft_azimuth_deg, earth_rate=earth_rate))
    temps = {}
    if self_heating_k:
        temps = dict(temp_coeff_f=errors.temp_coeff_f, temp_coeff_w=errors.temp_coeff_w,
                     temp_ref_c=run.mean_temperature_c)
    truth = truth_calibration(errors.S_f, run.mean_b_f, errors.S_w, run.mean_b_w,
                              lever_arm_m=lever if lever_arm_m else None,
                              G=errors.G if g_sensitivity else None, **temps,
                              imu={"serial": meta["imu"]["serial"]},
                              source={"simulation": meta["simulation"], "created": meta["created"]})
    truth.extra = {"tilt_rad": float(site.tilt_rad), "sigma_f": sigma_f, "sigma_w": sigma_w}
    return recording, truth


def _unit(v):
    return v / np.linalg.norm(v)
