"""Procedure files (DESIGN.md section 6): YAML -> a validated :class:`Procedure`.

Technicians edit these files by hand, so every refusal names the file, the line and the key, and says what was
expected::

    paper.yaml:12: mountings[1].steps[0].spin.rate: expected a rate such as '2 rad/s', '120 deg/s' or '30 rpm', got '2 m/s'

Schema (``format: benchctl-procedure/1``)::

    format: benchctl-procedure/1
    name: paper-T40                      # required
    description: "..."                   # optional
    sample_rate: 100 Hz                  # required (frequency)
    site: {gravity: 9.81, latitude_deg: 55.7, shaft_azimuth_deg: 0.0, earth_rate: false}   # optional; shaft: vertical
    imu: {gyro_range: 500 deg/s, accel_range: 16 g}   # optional: the IMU's measurement range (check refuses a
                                                      # spin at or beyond the gyro's)
    defaults: {accel: 1 rad/s^2, settle: 2 s}     # optional; per-step values override them
    mountings:                           # required, at least one
      - name: x-along-shaft              # required, unique
        axis: +x                         # optional: nominal IMU axis along the shaft (+x ... -z)
        prompt: "Fix the IMU ..."        # required: what the operator is asked to do
        steps:                           # required, at least one; each is {stop: {...}} or {spin: {...}}
          - stop: {duration: 40 s, settle: 2 s}
          - spin: {rate: 2 rad/s, duration: 40 s, accel: 1 rad/s^2, settle: 2 s}
    solve: {methods: [fft], gauge: symmetric}     # optional; these are the defaults. The first method gives
                                                  # RUN/calibration.yaml and the verdict; the others
                                                  # RUN/calibration-<method>.yaml beside it
    limits:                              # optional; a missing limit is not checked
      marginal: 0.8                      # MARGINAL above marginal * limit, FAIL above the limit
      accelerometer: {scale_error: 0.05, misalignment: 0.05, bias: 0.5 m/s^2, bias_std: 1e-3 m/s^2}
      gyroscope:     {scale_error: 0.05, misalignment: 0.05, bias: 0.05 rad/s, bias_std: 1e-4 rad/s}
      residual:      {accel_rms: 0.01 m/s^2, gyro_rms: 0.01 rad/s}
    planned: {noise: {...}, targets: {...}, model: {...}, remount: 60 s}   # optional; written by benchctl plan:
                                                  # the noise, targets and remount time it was planned for
                                                  # (benchctl/planner/spec.py), which check predicts with

Numbers are SI unless written with a unit. Unknown keys are refused (a misspelt ``duraton`` must not be
silently ignored).
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from benchctl.errors import InputError
from benchctl.yamlpos import YamlDocument

FORMAT = "benchctl-procedure/1"
AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
from benchctl.solve import METHODS  # noqa: E402  auto, fft, ekf, mle: the solvers `benchctl solve` runs
GAUGES = ("symmetric", "upper-triangular")
DEFAULT_ACCEL_RAD_S2 = 1.0
DEFAULT_SETTLE_S = 2.0
MAX_FILE_BYTES = 1 << 20  # a procedure is a few kB; anything near this is not one


class ProcedureError(InputError):
    """A procedure file that does not follow the schema; the message says file:line: key: what was expected."""


# ============================================================================================== quantities
_DEG = math.pi / 180.0
_G0 = 9.80665  # standard gravity, m/s^2 (the unit g and mg)
# kind -> (unit -> SI factor, examples for the message, description)
UNITS: dict[str, tuple[dict[str, float], str]] = {
    "duration": ({"s": 1.0, "sec": 1.0, "ms": 1e-3, "min": 60.0, "h": 3600.0}, "a duration such as '40 s', '2 min' or '500 ms'"),
    "rate": ({"rad/s": 1.0, "deg/s": _DEG, "°/s": _DEG, "rpm": 2 * math.pi / 60.0, "rev/s": 2 * math.pi},
             "a rate such as '2 rad/s', '120 deg/s' or '30 rpm'"),
    "accel": ({"rad/s^2": 1.0, "rad/s²": 1.0, "rad/s2": 1.0, "deg/s^2": _DEG, "deg/s²": _DEG, "deg/s2": _DEG},
              "an angular acceleration such as '1 rad/s^2' or '60 deg/s^2'"),
    "frequency": ({"hz": 1.0, "khz": 1e3}, "a frequency such as '100 Hz'"),
    "acceleration": ({"m/s^2": 1.0, "m/s²": 1.0, "m/s2": 1.0, "mg": 1e-3 * _G0, "ug": 1e-6 * _G0, "µg": 1e-6 * _G0,
                      "g": _G0}, "an acceleration such as '0.5 m/s^2', '50 mg' or '0.05 g'"),
    "angular_rate": ({"rad/s": 1.0, "deg/s": _DEG, "°/s": _DEG, "deg/h": _DEG / 3600.0, "°/h": _DEG / 3600.0,
                      "mrad/s": 1e-3}, "an angular rate such as '0.05 rad/s', '1 deg/s' or '100 deg/h'"),
    "ratio": ({"": 1.0, "%": 1e-2, "ppm": 1e-6}, "a ratio such as '0.05', '5 %' or '500 ppm'"),
    "angle": ({"rad": 1.0, "mrad": 1e-3, "deg": _DEG, "°": _DEG, "arcmin": _DEG / 60.0, "arcsec": _DEG / 3600.0},
              "an angle such as '0.05 rad', '2 mrad' or '1 deg'"),
}
_CASE_INSENSITIVE = {"frequency"}
_QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*$")


def parse_quantity(value: Any, kind: str) -> float:
    """SI value of ``value``: a bare number (already SI) or a string ``"<number> <unit>"`` of ``kind``.

    Kinds: duration (s, min, ms, h), rate (rad/s, deg/s, rpm, rev/s), accel (rad/s^2, deg/s^2), frequency (Hz),
    acceleration (m/s^2, mg, g), angular_rate (rad/s, deg/s, deg/h), ratio (bare, %, ppm), angle (rad, mrad,
    deg, arcsec). Raises ValueError("expected <kind with examples>, got <value>").
    """
    units, expected = UNITS[kind]
    if isinstance(value, bool) or value is None:
        raise ValueError(f"expected {expected}, got {value!r}")
    if isinstance(value, (int, float)):
        number, unit = float(value), ""
    elif isinstance(value, str):
        match = _QUANTITY.match(value)
        if not match:
            raise ValueError(f"expected {expected}, got {value!r}")
        number, unit = float(match.group(1)), match.group(2)
    else:
        raise ValueError(f"expected {expected}, got {value!r}")
    key = unit.lower() if kind in _CASE_INSENSITIVE else unit
    if unit == "" and kind != "ratio":
        factor = 1.0  # bare numbers are SI
    elif key in units:
        factor = units[key]
    else:
        raise ValueError(f"expected {expected}, got {value!r}")
    result = number * factor
    if not math.isfinite(result):
        raise ValueError(f"expected {expected}, got {value!r}")
    return result


# ============================================================================================== model
@dataclass(frozen=True)
class StopStep:
    """Table at rest for ``duration_s`` s, after ``settle_s`` s of rest (ramp-down and remount vibration)."""

    duration_s: float
    settle_s: float

    kind = "stop"


@dataclass(frozen=True)
class SpinStep:
    """Table at ``rate_rad_s`` for ``duration_s`` s; reached with ``accel_rad_s2``, then ``settle_s`` s of wait."""

    rate_rad_s: float
    duration_s: float
    accel_rad_s2: float
    settle_s: float

    kind = "spin"


Step = StopStep | SpinStep


@dataclass(frozen=True)
class Mounting:
    """One way of fixing the IMU: ``axis`` is the nominal IMU axis along the shaft ("+x" ... "-z") or None."""

    name: str
    axis: str | None
    prompt: str
    steps: tuple[Step, ...]


@dataclass(frozen=True)
class Verdict:
    """One acceptance check: |value| against its limit."""

    name: str
    value: float
    limit: float
    verdict: str  # PASS | MARGINAL | FAIL

    def __iter__(self):
        return iter((self.name, self.value, self.limit, self.verdict))


@dataclass(frozen=True)
class TriadLimits:
    """Limits for one triad: scale_error |S_ii - 1|, misalignment |S_ij| (rad), bias |b_i| (SI), bias_std
    (1-sigma uncertainty of b_i, SI). None: not checked."""

    scale_error: float | None = None
    misalignment: float | None = None
    bias: float | None = None
    bias_std: float | None = None


@dataclass(frozen=True)
class Limits:
    """Acceptance limits. A value is MARGINAL above ``marginal * limit`` and FAIL above ``limit``."""

    marginal: float = 0.8
    accelerometer: TriadLimits = field(default_factory=TriadLimits)
    gyroscope: TriadLimits = field(default_factory=TriadLimits)
    accel_rms: float | None = None  # residual RMS, m/s^2
    gyro_rms: float | None = None  # residual RMS, rad/s

    def _verdict(self, name: str, value: float, limit: float) -> Verdict:
        value = float(value)
        if not math.isfinite(value) or abs(value) > limit:
            word = "FAIL"
        elif abs(value) > self.marginal * limit:
            word = "MARGINAL"
        else:
            word = "PASS"
        return Verdict(name, value, float(limit), word)

    def evaluate(self, calibration: Any) -> list[Verdict]:
        """Verdicts for a calibration with ``S_f, b_f, S_w, b_w`` (3x3, 3), optional ``b_f_std, b_w_std`` and
        ``residuals`` (dict with accel_rms, gyro_rms) — the worst element of each triad quantity."""
        out: list[Verdict] = []
        for triad, limits, S_name, b_name in (("accelerometer", self.accelerometer, "S_f", "b_f"),
                                              ("gyroscope", self.gyroscope, "S_w", "b_w")):
            S = np.asarray(getattr(calibration, S_name), dtype=float)
            b = np.asarray(getattr(calibration, b_name), dtype=float)
            if limits.scale_error is not None:
                out.append(self._verdict(f"{triad}.scale_error", _worst(np.diag(S) - 1.0), limits.scale_error))
            if limits.misalignment is not None:
                off = S[~np.eye(3, dtype=bool)]
                out.append(self._verdict(f"{triad}.misalignment", _worst(off), limits.misalignment))
            if limits.bias is not None:
                out.append(self._verdict(f"{triad}.bias", _worst(b), limits.bias))
            if limits.bias_std is not None:
                std = getattr(calibration, f"{b_name}_std", None)
                value = _worst(np.asarray(std, dtype=float)) if std is not None else math.inf
                out.append(self._verdict(f"{triad}.bias_std", value, limits.bias_std))
        residuals = getattr(calibration, "residuals", None) or {}
        for key, limit in (("accel_rms", self.accel_rms), ("gyro_rms", self.gyro_rms)):
            if limit is not None:
                value = residuals.get(key) if isinstance(residuals, dict) else getattr(residuals, key, None)
                out.append(self._verdict(f"residual.{key}", math.inf if value is None else value, limit))
        return out


def _worst(values: np.ndarray) -> float:
    """The element of largest magnitude (sign kept)."""
    values = np.ravel(values)
    return float(values[np.argmax(np.abs(values))]) if values.size else 0.0


def overall_verdict(verdicts: list[Verdict]) -> str:
    """FAIL if any check fails, else MARGINAL if any is marginal, else PASS."""
    words = {v.verdict for v in verdicts}
    return "FAIL" if "FAIL" in words else "MARGINAL" if "MARGINAL" in words else "PASS"


@dataclass(frozen=True)
class Procedure:
    """A validated procedure. ``site`` has gravity (m/s^2), latitude_deg, shaft_azimuth_deg, earth_rate."""

    name: str
    description: str
    sample_rate_hz: float
    site: dict
    mountings: tuple[Mounting, ...]
    methods: tuple[str, ...]
    gauge: str
    limits: Limits
    sha256: str
    path: Path | None = None
    imu_range: dict = field(default_factory=dict)  # {gyroscope_rad_s, accelerometer_m_s2} as stated (imu:)
    planned: Any = None  # benchctl.planner.spec.Planned: what ``benchctl plan`` planned it for, when it did

    def plan(self) -> list[dict]:
        """The timed plan: one entry per step with mounting index, step, ramp_s, settle_s, duration_s and the
        bench time it starts at (s, remounting not counted). The table is at rest at each mounting's start and
        is brought to rest at its end (ramp down at the last spin's acceleration)."""
        entries = []
        t = 0.0
        for m_index, mounting in enumerate(self.mountings):
            rate, accel = 0.0, DEFAULT_ACCEL_RAD_S2
            for s_index, step in enumerate(mounting.steps):
                target = step.rate_rad_s if isinstance(step, SpinStep) else 0.0
                if isinstance(step, SpinStep):
                    accel = step.accel_rad_s2
                ramp = abs(target - rate) / accel
                entries.append({"mounting": m_index, "step": s_index, "kind": step.kind, "start_s": t,
                                "ramp_s": ramp, "settle_s": step.settle_s, "duration_s": step.duration_s,
                                "rate_rad_s": target})
                t += ramp + step.settle_s + step.duration_s
                rate = target
            if rate != 0.0:
                entries.append({"mounting": m_index, "step": None, "kind": "ramp-down", "start_s": t,
                                "ramp_s": abs(rate) / accel, "settle_s": 0.0, "duration_s": 0.0, "rate_rad_s": 0.0})
                t += abs(rate) / accel
        return entries

    def bench_time_s(self) -> float:
        """Total bench time (s): steps, ramps and settles; remounting time not included."""
        return sum(e["ramp_s"] + e["settle_s"] + e["duration_s"] for e in self.plan())


# ============================================================================================== loader
class _Validator:
    """Walks the safely loaded data with the document's node marks at hand."""

    def __init__(self, doc: YamlDocument):
        self.doc = doc

    def fail(self, path: tuple, message: str) -> ProcedureError:
        return self.doc.error(path, message)  # type: ignore[return-value]

    def mapping(self, value: Any, path: tuple, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> dict:
        if not isinstance(value, dict):
            raise self.fail(path, f"expected a mapping with keys {', '.join(allowed)}, got {_show(value)}")
        for key in value:
            if key not in allowed:
                raise self.fail(path + (key,), f"unknown key {key!r}; expected one of {', '.join(allowed)}")
        for key in required:
            if key not in value:
                raise self.fail(path, f"missing required key {key!r}")
        return value

    def quantity(self, mapping: dict, path: tuple, kind: str, *, default: float | None = None,
                 check: Callable[[float], bool] | None = None, check_text: str = "") -> float | None:
        key = path[-1]
        if key not in mapping or mapping[key] is None:
            return default
        try:
            value = parse_quantity(mapping[key], kind)
        except ValueError as exc:
            raise self.fail(path, str(exc)) from None
        if check is not None and not check(value):
            raise self.fail(path, f"expected {check_text}, got {_show(mapping[key])}")
        return value

    def text(self, mapping: dict, path: tuple, *, required: bool = False, default: str = "") -> str:
        key = path[-1]
        if key not in mapping or mapping[key] is None:
            if required:
                raise self.fail(path[:-1], f"missing required key {key!r}")
            return default
        value = mapping[key]
        if not isinstance(value, str) or (required and not value.strip()):
            raise self.fail(path, f"expected a non-empty text, got {_show(value)}")
        return value


def _show(value: Any) -> str:
    return repr(value) if not isinstance(value, (dict, list)) else type(value).__name__.replace("dict", "a mapping").replace("list", "a list")


_TOP_KEYS = ("format", "name", "description", "sample_rate", "site", "imu", "defaults", "mountings", "solve",
             "limits", "planned")
_SITE_KEYS = ("gravity", "latitude_deg", "shaft_azimuth_deg", "earth_rate", "shaft")
_TRIAD_KEYS = ("scale_error", "misalignment", "bias", "bias_std")


def load_procedure(path: str | os.PathLike) -> Procedure:
    """Read and validate a procedure file; raises ProcedureError naming file, line and key."""
    path = Path(path)
    doc = YamlDocument.from_file(path, ProcedureError, what="procedure file", max_bytes=MAX_FILE_BYTES)
    proc = parse_procedure(doc)
    return Procedure(**{**proc.__dict__, "sha256": hashlib.sha256(doc.raw).hexdigest(), "path": path})


def parse_procedure(doc: YamlDocument) -> Procedure:
    """Validate a loaded document (see the module docstring for the schema)."""
    v = _Validator(doc)
    data = v.mapping(doc.data, (), _TOP_KEYS, required=("format", "name", "sample_rate", "mountings"))
    if data["format"] != FORMAT:
        raise v.fail(("format",), f"unknown format {data['format']!r}; expected {FORMAT!r}")
    name = v.text(data, ("name",), required=True)
    description = v.text(data, ("description",))
    sample_rate = v.quantity(data, ("sample_rate",), "frequency", check=lambda x: x > 0,
                             check_text="a sample rate > 0 Hz")
    if sample_rate is None:
        raise v.fail(("sample_rate",), "expected a frequency such as '100 Hz', got None")

    site = _parse_site(v, data.get("site"))
    imu = v.mapping(data.get("imu") or {}, ("imu",), ("gyro_range", "accel_range"))
    imu_range = {name: value for name, value in (
        ("gyroscope_rad_s", v.quantity(imu, ("imu", "gyro_range"), "rate", check=lambda x: x > 0,
                                       check_text="a range > 0 such as '500 deg/s'")),
        ("accelerometer_m_s2", v.quantity(imu, ("imu", "accel_range"), "acceleration", check=lambda x: x > 0,
                                          check_text="a range > 0 such as '16 g'"))) if value is not None}

    defaults = v.mapping(data.get("defaults") or {}, ("defaults",), ("accel", "settle"))
    default_accel = v.quantity(defaults, ("defaults", "accel"), "accel", default=DEFAULT_ACCEL_RAD_S2,
                               check=lambda x: x > 0, check_text="an acceleration > 0")
    default_settle = v.quantity(defaults, ("defaults", "settle"), "duration", default=DEFAULT_SETTLE_S,
                                check=lambda x: x >= 0, check_text="a settling time >= 0 s")

    mountings_raw = data["mountings"]
    if not isinstance(mountings_raw, list) or not mountings_raw:
        raise v.fail(("mountings",), f"expected a non-empty list of mountings, got {_show(mountings_raw)}")
    mountings = []
    names: dict[str, int] = {}
    for i, m_raw in enumerate(mountings_raw):
        mp = ("mountings", i)
        m = v.mapping(m_raw, mp, ("name", "axis", "prompt", "steps"), required=("name", "prompt", "steps"))
        m_name = v.text(m, mp + ("name",), required=True)
        if m_name in names:
            raise v.fail(mp + ("name",), f"mounting name {m_name!r} is already used by mountings[{names[m_name]}]; "
                                         "expected unique names")
        names[m_name] = i
        axis = m.get("axis")
        if axis is not None and axis not in AXES:
            raise v.fail(mp + ("axis",), f"expected one of {', '.join(AXES)} (the IMU axis along the shaft), "
                                         f"got {_show(axis)}")
        prompt = v.text(m, mp + ("prompt",), required=True)
        steps_raw = m["steps"]
        if not isinstance(steps_raw, list) or not steps_raw:
            raise v.fail(mp + ("steps",), f"expected a non-empty list of steps (stop, spin), got {_show(steps_raw)}")
        steps = tuple(_parse_step(v, s, mp + ("steps", j), default_accel, default_settle)
                      for j, s in enumerate(steps_raw))
        mountings.append(Mounting(name=m_name, axis=axis, prompt=prompt, steps=steps))

    solve = v.mapping(data.get("solve") or {}, ("solve",), ("methods", "gauge"))
    methods = solve.get("methods", ["fft"])
    if isinstance(methods, str):
        methods = [methods]
    if not isinstance(methods, list) or not methods:
        raise v.fail(("solve", "methods"), f"expected a non-empty list of {', '.join(METHODS)}, got {_show(methods)}")
    for j, method in enumerate(methods):
        if method not in METHODS:
            raise v.fail(("solve", "methods", j), f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    gauge = solve.get("gauge", "symmetric")
    if gauge not in GAUGES:
        raise v.fail(("solve", "gauge"), f"expected one of {', '.join(GAUGES)}, got {_show(gauge)}")

    limits = _parse_limits(v, data.get("limits"))
    planned = None
    if data.get("planned") is not None:
        from benchctl.planner.spec import parse_planned  # the plan spec's own parsers (it imports this module)

        planned = parse_planned(v, data["planned"])
    return Procedure(name=name, description=description, sample_rate_hz=sample_rate, site=site,
                     mountings=tuple(mountings), methods=tuple(methods), gauge=gauge, limits=limits, sha256="",
                     path=None, imu_range=imu_range, planned=planned)


def _parse_site(v: _Validator, raw: Any) -> dict:
    site = v.mapping(raw or {}, ("site",), _SITE_KEYS)
    gravity = v.quantity(site, ("site", "gravity"), "acceleration", default=9.81, check=lambda x: 9.7 <= x <= 9.9,
                         check_text="the local gravity in m/s^2 (9.7 to 9.9)")
    latitude = site.get("latitude_deg")
    if latitude is not None and (not _is_number(latitude) or not -90 <= latitude <= 90):
        raise v.fail(("site", "latitude_deg"), f"expected a latitude in degrees, -90 to 90, got {_show(latitude)}")
    azimuth = site.get("shaft_azimuth_deg")
    if azimuth is not None and (not _is_number(azimuth) or not -360 <= azimuth <= 360):
        raise v.fail(("site", "shaft_azimuth_deg"), f"expected degrees clockwise from North (-360 to 360), got "
                                                    f"{_show(azimuth)}")
    earth_rate = site.get("earth_rate", False)
    if earth_rate is None:
        earth_rate = False
    if not isinstance(earth_rate, bool):
        raise v.fail(("site", "earth_rate"), f"expected true or false, got {_show(earth_rate)}")
    if earth_rate:
        for key, value in (("latitude_deg", latitude), ("shaft_azimuth_deg", azimuth)):
            if value is None:
                raise v.fail(("site",), f"earth_rate is true but {key!r} is missing; expected it (deg) to model "
                                        "the Earth rate")
    out = {"gravity": gravity, "latitude_deg": None if latitude is None else float(latitude),
           "shaft_azimuth_deg": None if azimuth is None else float(azimuth), "earth_rate": earth_rate}
    shaft = site.get("shaft")
    if shaft is not None:  # DESIGN.md 8: the table axis horizontal (default) or vertical
        if shaft not in ("horizontal", "vertical"):
            raise v.fail(("site", "shaft"), f"expected 'horizontal' or 'vertical', got {_show(shaft)}")
        out["shaft"] = shaft
    return out


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _parse_step(v: _Validator, raw: Any, path: tuple, default_accel: float, default_settle: float) -> Step:
    if not isinstance(raw, dict) or len(raw) != 1:
        raise v.fail(path, f"expected one of {{stop: {{duration: ...}}}} or {{spin: {{rate: ..., duration: ...}}}}, "
                           f"got {_show(raw)}")
    (kind, body), = raw.items()
    if kind not in ("stop", "spin"):
        raise v.fail(path + (kind,), f"unknown step {kind!r}; expected 'stop' or 'spin'")
    sp = path + (kind,)
    positive = dict(check=lambda x: x > 0)
    if kind == "stop":
        body = v.mapping(body, sp, ("duration", "settle"), required=("duration",))
        return StopStep(
            duration_s=v.quantity(body, sp + ("duration",), "duration", **positive, check_text="a duration > 0 s"),
            settle_s=v.quantity(body, sp + ("settle",), "duration", default=default_settle, check=lambda x: x >= 0,
                                check_text="a settling time >= 0 s"))
    body = v.mapping(body, sp, ("rate", "duration", "accel", "settle"), required=("rate", "duration"))
    return SpinStep(
        rate_rad_s=v.quantity(body, sp + ("rate",), "rate", check=lambda x: x != 0,
                              check_text="a non-zero rate (use a stop for zero)"),
        duration_s=v.quantity(body, sp + ("duration",), "duration", **positive, check_text="a duration > 0 s"),
        accel_rad_s2=v.quantity(body, sp + ("accel",), "accel", default=default_accel, **positive,
                                check_text="an acceleration > 0"),
        settle_s=v.quantity(body, sp + ("settle",), "duration", default=default_settle, check=lambda x: x >= 0,
                            check_text="a settling time >= 0 s"))


def _parse_limits(v: _Validator, raw: Any) -> Limits:
    if raw is None:
        return Limits()
    data = v.mapping(raw, ("limits",), ("marginal", "accelerometer", "gyroscope", "residual"))
    marginal = v.quantity(data, ("limits", "marginal"), "ratio", default=0.8, check=lambda x: 0 < x <= 1,
                          check_text="a fraction of the limit, 0 < marginal <= 1")
    nonneg = dict(check=lambda x: x >= 0, check_text="a limit >= 0")

    def triad(name: str, bias_kind: str) -> TriadLimits:
        tp = ("limits", name)
        t = v.mapping(data.get(name) or {}, tp, _TRIAD_KEYS)
        return TriadLimits(scale_error=v.quantity(t, tp + ("scale_error",), "ratio", **nonneg),
                           misalignment=v.quantity(t, tp + ("misalignment",), "angle", **nonneg),
                           bias=v.quantity(t, tp + ("bias",), bias_kind, **nonneg),
                           bias_std=v.quantity(t, tp + ("bias_std",), bias_kind, **nonneg))

    residual = v.mapping(data.get("residual") or {}, ("limits", "residual"), ("accel_rms", "gyro_rms"))
    return Limits(marginal=marginal, accelerometer=triad("accelerometer", "acceleration"),
                  gyroscope=triad("gyroscope", "angular_rate"),
                  accel_rms=v.quantity(residual, ("limits", "residual", "accel_rms"), "acceleration", **nonneg),
                  gyro_rms=v.quantity(residual, ("limits", "residual", "gyro_rms"), "angular_rate", **nonneg))
