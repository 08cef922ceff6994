"""What ``benchctl check`` predicts for a procedure: bench time and the bound's J's, for people and line software.

A procedure written by ``benchctl plan`` says in its ``planned:`` section the noise, model, targets and remount
time it was planned for; the prediction uses them. Any other procedure is predicted with the seed paper's noise
(1e-3 m/s^2 and 1e-3 rad/s per sample, DESIGN.md section 7) and no remounting time.
"""

from __future__ import annotations

import math

import numpy as np

PAPER_SIGMA = 1e-3  # white noise per sample of the seed paper's experiment (both triads)
REPORT_FORMAT = "benchctl-check/1"


def noise_of(procedure) -> tuple[np.ndarray, np.ndarray, str]:
    """(sigma_f (3) m/s^2, sigma_w (3) rad/s per sample, where it came from) for the procedure's bound."""
    planned = getattr(procedure, "planned", None)
    if planned is None:
        return np.full(3, PAPER_SIGMA), np.full(3, PAPER_SIGMA), "default: the seed paper's 1e-3 per sample"
    sf, sw = planned.noise.per_sample(procedure.sample_rate_hz)
    return sf, sw, "planned: the densities in the procedure's planned section"


def bound_options(procedure) -> dict:
    """crlb_for_procedure options of the model the procedure was planned for."""
    planned = getattr(procedure, "planned", None)
    if planned is None:
        return {}
    out = {"lever_arm": planned.model.lever_arm}
    if planned.model.g_sensitivity:
        out["g_sensitivity"] = True
    return out


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def predict(procedure) -> tuple[dict, object]:
    """(report, CrlbResult): the report is what ``check --json`` prints (format benchctl-check/1): bench time
    (motion, settling and, when planned, remounting), the plan's steps, the noise used, the predicted J's and
    per-entry 1-sigma, observability and problems, and each planned target against its prediction. A missed
    target is added to the result's problems and limit failures (check refuses the plan)."""
    from benchctl.calib.crlb import check_plan

    sf, sw, source = noise_of(procedure)
    result = check_plan(procedure, sigma_f=sf, sigma_w=sw, **bound_options(procedure))
    planned = getattr(procedure, "planned", None)
    targets = []
    for tg in (planned.targets if planned is not None else ()):
        value = tg.achieved(result.J, result.std)
        met = bool(value <= tg.value * (1 + 1e-9))
        targets.append({"key": tg.key, "label": tg.label(), "unit": tg.unit(), "target": tg.value,
                        "predicted": _num(value), "met": met})
        if not met:
            result.problems.append(f"The predicted {tg.label()} {value:.3g} {tg.unit()} misses the planned target "
                                   f"{tg.value:.3g} {tg.unit()} (planned.{tg.key[len('targets.'):]}).".replace(
                                       "  ", " "))
            result.limit_failures.append(f"planned.{tg.key}")
    motion = procedure.bench_time_s()
    remount = planned.remount_s if planned is not None else None
    report = {
        "format": REPORT_FORMAT,
        "file": str(procedure.path) if procedure.path else None, "name": procedure.name,
        "sha256": procedure.sha256, "valid": True,
        "bench_time_s": motion + (remount or 0.0) * len(procedure.mountings),
        "motion_time_s": motion, "remount_s": remount, "mountings": len(procedure.mountings),
        "recording_s": sum(s.duration_s for m in procedure.mountings for s in m.steps),
        "sample_rate_hz": procedure.sample_rate_hz, "methods": list(procedure.methods), "gauge": procedure.gauge,
        "steps": [{k: (v if not isinstance(v, float) else float(v)) for k, v in e.items()} for e in procedure.plan()],
        "noise": {"accelerometer": np.asarray(sf).tolist(), "gyroscope": np.asarray(sw).tolist(),
                  "unit": "per sample (m/s^2, rad/s)", "source": source},
        "model": bound_options(procedure) or {"lever_arm": False},
        "predicted": {triad: {j: _num(v) for j, v in values.items()} for triad, values in result.J.items()},
        "predicted_std": {triad: {q: [_num(x) for x in np.ravel(v)] for q, v in groups.items()}
                          for triad, groups in result.std.items()},
        "observable": not result.unobservable, "weak": list(result.weak),
        "targets": targets, "meets_targets": all(t["met"] for t in targets) if targets else None,
        "problems": list(result.problems), "ok": result.ok,
    }
    return report, result
