"""How well a calibration explains a recording's own static poses and motions: the scores imucal and imu_tk are
judged by, computed the same way for any solver's result on any recording.

* per pose: | |mean calibrated f| - g | (m/s^2), and its RMS and largest over the poses;
* per motion between two poses: the angle (deg) between the gravity direction of the pose before, carried
  through the motion by the integrated calibrated gyro (``strapdown``), and the one measured at the pose after;
  its RMS over the motions (imu_tk's consistency);
* per motion with a known angle: the angle of the integrated calibrated rate (deg) and its error against the
  known one (imucal's 360 deg rotations). For a rotation about a fixed axis that is |sum of w dt|.

``g`` defaults to the recording's site gravity; pass the peer's value (imu_tk used 9.81744) to score like it.
"""

from __future__ import annotations

import numpy as np

from benchctl.calib import strapdown as sd
from benchctl.calib.experiment import as_experiment, poses_and_motions


def consistency_scores(recording, calibration, gravity: float | None = None) -> dict:
    """The scores of the module docstring for one recording and calibration; plain floats and lists."""
    exp = as_experiment(recording)
    g = float(exp.site.gravity if gravity is None else gravity)
    poses, motions = poses_and_motions(exp)
    up, norm_err = [], []
    for p in poses:
        f, _ = calibration.apply(exp.accel[p.samples], exp.gyro[p.samples])
        m = f.mean(axis=0)
        norm_err.append(float(np.linalg.norm(m) - g))
        up.append(m / np.linalg.norm(m))
    transport, rotations = [], []
    for mo in motions:
        t = exp.t[mo.samples]
        _, w = calibration.apply(exp.accel[mo.samples], exp.gyro[mo.samples])
        if mo.before is not None and mo.after is not None:
            R = sd.net_rotation(w, t)
            c = float(np.clip((R.T @ up[mo.before]) @ up[mo.after], -1.0, 1.0))
            transport.append(float(np.degrees(np.arccos(c))))
        if mo.angle is not None:
            W = sd.trapezoid_weights(t) @ w
            angle = float(np.degrees(np.linalg.norm(W)))
            rotations.append({"segment": None if mo.segment is None else mo.segment.index + 1,
                              "integrated_deg": angle, "known_deg": float(np.degrees(abs(mo.angle))),
                              "error_deg": angle - float(np.degrees(abs(mo.angle)))})
    err = np.array(norm_err)
    out = {"gravity_m_s2": g, "poses": len(poses),
           "pose_norm_error_m_s2": err.tolist(),
           "pose_norm_rms_m_s2": float(np.sqrt(np.mean(err**2))) if len(err) else None,
           "pose_norm_max_m_s2": float(np.max(np.abs(err))) if len(err) else None,
           "transport_angle_deg": transport,
           "transport_rms_deg": float(np.sqrt(np.mean(np.square(transport)))) if transport else None,
           "rotations": rotations,
           "rotation_max_error_deg": max((abs(r["error_deg"]) for r in rotations), default=None)}
    return out


def format_scores(scores: dict) -> str:
    """Lines for the console."""
    lines = [f"consistency on the recording's own poses and motions (g = {scores['gravity_m_s2']:g} m/s^2):"]
    if scores["poses"]:
        lines.append(f"  |mean f| - g over {scores['poses']} poses: RMS {scores['pose_norm_rms_m_s2']:.3g} m/s^2, "
                     f"largest {scores['pose_norm_max_m_s2']:.3g} m/s^2")
    if scores["transport_angle_deg"]:
        lines.append(f"  gravity carried by the gyro to the next pose: RMS {scores['transport_rms_deg']:.3g} deg over "
                     f"{len(scores['transport_angle_deg'])} motions")
    for r in scores["rotations"]:
        lines.append(f"  rotation (segment {r['segment']}): integrated {r['integrated_deg']:.4f} deg, known "
                     f"{r['known_deg']:.4f} deg, error {r['error_deg']:+.4f} deg")
    return "\n".join(lines)
