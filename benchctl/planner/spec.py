"""The plan spec ``benchctl-plan-spec/1``: what a calibration must achieve and what the bench can do.

``benchctl plan SPEC`` turns one into the shortest procedure that meets it (:mod:`benchctl.planner`)::

    format: benchctl-plan-spec/1
    name: eol-fast                    # optional: the procedure's name (default: the spec file's stem)
    noise: {accelerometer: 1e-4 m/s^2/sqrt(Hz), gyroscope: 1e-4 rad/s/sqrt(Hz)}   # white noise densities
    # noise: {from: runs/RUN}         # or: the densities of an earlier run's stops (relative to this file)
    targets:                          # 1-sigma: a number is the J of DESIGN.md 7 (RMS over the triad's entries),
      accelerometer: {scale: 1.0e-6, misalignment: 3.0e-6 rad, bias: 8.0e-6 m/s^2}
      gyroscope: {scale: 2.0e-6, misalignment: 2.0e-6 rad, bias: [6e-6 rad/s, 6e-6 rad/s, 3e-6 rad/s]}
                                      # a list: per axis (x y z), misalignment per entry (xy xz yx yz zx zy)
    model: {lever_arm: false, g_sensitivity: false, earth_rate: false}   # what the solvers estimate / model
    site: {gravity: 9.81, latitude_deg: 55.7, shaft_azimuth_deg: 0.0}     # as in procedures
    bench:
      max_rate: 8 rad/s               # required, as the remaining four
      max_accel: 1 rad/s^2
      remount: 60 s                   # operator time per mounting
      settle: 2 s                     # wait before each recorded step
      sample_rate: 100 Hz
      orientations: [+x, -x, +y, -y, +z, -z]   # IMU axes the fixture can put along the shaft (default: all six)
      max_segment: 30 min             # optional: longest step (ramp, settle and record), as station files say
      max_run: 4 h                    # optional: longest run (motion and settling)
    solve: {methods: [auto], gauge: symmetric}   # optional: copied into the procedure
    limits: {...}                     # optional: the procedure's acceptance limits, copied

Quantities take the units of procedures (``benchctl.procedure.parse_quantity``); noise densities are an
acceleration or an angular rate per sqrt(Hz) (``1e-4 m/s^2/sqrt(Hz)``, ``25 ug/sqrt(Hz)``,
``0.005 deg/s/sqrt(Hz)``), a gyro's also an angle random walk (``0.3 deg/sqrt(h)``). The white noise per sample
is the density times sqrt(sample rate). Every refusal names the file, the line and the key.

The procedure that ``plan`` writes carries the spec's noise, targets, model and remount time in a ``planned:``
section (parsed by :func:`parse_planned`), so that ``benchctl check`` predicts its accuracy with the noise it was
planned for and compares it with the targets.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchctl.errors import InputError
from benchctl.procedure import AXES, _parse_limits, _parse_site, _show, _Validator, parse_quantity
from benchctl.yamlpos import YamlDocument

FORMAT = "benchctl-plan-spec/1"
TRIADS = ("accelerometer", "gyroscope")
QUANTITIES = ("scale", "misalignment", "bias")  # J1, J2, J3 of DESIGN.md section 7
J_OF = {"scale": "J1", "misalignment": "J2", "bias": "J3"}
ENTRIES = {"scale": ("x", "y", "z"), "misalignment": ("xy", "xz", "yx", "yz", "zx", "zy"), "bias": ("x", "y", "z")}
TARGET_KIND = {"scale": {"accelerometer": "ratio", "gyroscope": "ratio"},
               "misalignment": {"accelerometer": "angle", "gyroscope": "angle"},
               "bias": {"accelerometer": "acceleration", "gyroscope": "angular_rate"}}
SI_UNIT = {("accelerometer", "scale"): "", ("gyroscope", "scale"): "", ("accelerometer", "misalignment"): "rad",
           ("gyroscope", "misalignment"): "rad", ("accelerometer", "bias"): "m/s^2", ("gyroscope", "bias"): "rad/s"}
DENSITY_UNIT = {"accelerometer": "m/s^2/sqrt(Hz)", "gyroscope": "rad/s/sqrt(Hz)"}
_PER_ROOT_HZ = re.compile(r"\s*/\s*(?:sqrt\(\s*hz\s*\)|√\s*hz|rt\s*hz|sqrt\s*hz)\s*$", re.IGNORECASE)
_RANDOM_WALK = {"deg/sqrt(h)": math.pi / 180.0 / 60.0, "deg/√h": math.pi / 180.0 / 60.0,
                "rad/sqrt(s)": 1.0, "rad/√s": 1.0, "deg/sqrt(s)": math.pi / 180.0}
_DENSITY_EXPECTED = {"accelerometer": "a noise density such as '1e-4 m/s^2/sqrt(Hz)' or '25 ug/sqrt(Hz)'",
                     "gyroscope": "a noise density such as '1e-4 rad/s/sqrt(Hz)', '0.005 deg/s/sqrt(Hz)' or "
                                  "'0.3 deg/sqrt(h)'"}
_TOP_KEYS = ("format", "name", "description", "noise", "targets", "model", "site", "bench", "solve", "limits")
_BENCH_KEYS = ("max_rate", "max_accel", "remount", "settle", "sample_rate", "orientations", "max_segment",
               "max_run")
_BENCH_REQUIRED = ("max_rate", "max_accel", "remount", "settle", "sample_rate")
_MODEL_KEYS = ("lever_arm", "g_sensitivity", "earth_rate")
MAX_FILE_BYTES = 1 << 20  # a spec is a few hundred bytes


class SpecError(InputError):
    """A plan spec that does not follow the schema; the message says file:line: key: what was expected."""


# ============================================================================================== model
@dataclass(frozen=True)
class Target:
    """One target: ``quantity`` of ``triad`` with 1-sigma ``value`` (SI); ``entry`` None for the J (RMS over the
    quantity's entries), else the index into ENTRIES[quantity] of the one entry it bounds."""

    triad: str
    quantity: str
    value: float
    entry: int | None = None

    @property
    def key(self) -> str:
        """``targets.gyroscope.scale`` or ``targets.gyroscope.scale[2]``: where it is in the spec."""
        return f"targets.{self.triad}.{self.quantity}" + ("" if self.entry is None else f"[{self.entry}]")

    def label(self) -> str:
        """``gyroscope scale J1`` or ``gyroscope scale z``."""
        which = J_OF[self.quantity] if self.entry is None else ENTRIES[self.quantity][self.entry]
        return f"{self.triad} {self.quantity} {which}"

    def unit(self) -> str:
        return SI_UNIT[(self.triad, self.quantity)]

    def achieved(self, J: dict, std: dict) -> float:
        """The bound's value of this target from a CrlbResult's J and per-entry std."""
        if self.entry is None:
            return float(J[self.triad][J_OF[self.quantity]])
        return float(np.asarray(std[self.triad][self.quantity])[self.entry])


@dataclass(frozen=True)
class Model:
    """What the solvers estimate besides S and b (lever arm, the gyros' g-sensitivity G) and whether they model
    the Earth rate (the site must then give latitude and shaft azimuth)."""

    lever_arm: bool = False
    g_sensitivity: bool = False
    earth_rate: bool = False


@dataclass(frozen=True)
class Bench:
    """What the bench can do: rates (rad/s), accelerations (rad/s^2), times (s), the sample rate (Hz) and the
    IMU axes the fixture can put along the shaft."""

    max_rate_rad_s: float
    max_accel_rad_s2: float
    remount_s: float
    settle_s: float
    sample_rate_hz: float
    orientations: tuple[str, ...] = AXES
    max_segment_s: float = math.inf
    max_run_s: float = math.inf


@dataclass(frozen=True)
class Noise:
    """White noise densities per channel (accelerometer x y z in m/s^2/sqrt(Hz), gyroscope x y z in
    rad/s/sqrt(Hz)) and where they came from."""

    accelerometer: tuple[float, float, float]
    gyroscope: tuple[float, float, float]
    source: str = "spec"

    def per_sample(self, sample_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
        """White noise per sample (sigma_f m/s^2, sigma_w rad/s; 3 each): density * sqrt(sample rate)."""
        root = math.sqrt(sample_rate_hz)
        return np.asarray(self.accelerometer) * root, np.asarray(self.gyroscope) * root


@dataclass(frozen=True)
class PlanSpec:
    name: str
    description: str
    noise: Noise
    targets: tuple[Target, ...]
    model: Model
    site: dict
    bench: Bench
    methods: tuple[str, ...] = ("auto",)
    gauge: str = "symmetric"
    limits: Any = None
    limits_raw: Any = None  # the spec's limits mapping as written, copied into the procedure
    path: Path | None = None
    sha256: str = ""
    doc: YamlDocument | None = field(default=None, repr=False, compare=False)

    def where(self, key: str) -> str:
        """``file:line: key`` of a spec key such as ``targets.gyroscope.scale`` (for messages)."""
        if self.doc is None:
            return key
        path: list = []
        for part in re.findall(r"[^.\[\]]+|\[\d+\]", key):
            path.append(int(part[1:-1]) if part.startswith("[") else part)
        return f"{self.doc.filename}:{self.doc.line(path)}: {key}"


# ============================================================================================== parsing
def parse_density(value: Any, triad: str) -> float:
    """SI noise density (per sqrt(Hz)) of ``value``: a bare number (SI) or '<number> <unit>/sqrt(Hz)' with an
    acceleration (accelerometer) or angular-rate (gyroscope) unit, or for a gyro an angle random walk
    ('0.3 deg/sqrt(h)'). Raises ValueError('expected ..., got ...')."""
    expected = _DENSITY_EXPECTED[triad]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        number = float(value)
    elif isinstance(value, str):
        text = value.strip()
        number = None
        walk = next((u for u in _RANDOM_WALK if triad == "gyroscope" and text.endswith(u)), None)
        if walk is not None:  # an angle random walk: the same white noise in other units
            head = text[: -len(walk)].strip()
            if not _is_plain_number(head):
                raise ValueError(f"expected {expected}, got {value!r}")
            number = float(head) * _RANDOM_WALK[walk]
        if number is None:
            stripped = _PER_ROOT_HZ.sub("", text)
            if stripped == text or not stripped:
                raise ValueError(f"expected {expected}, got {value!r}")
            try:
                number = parse_quantity(stripped, "acceleration" if triad == "accelerometer" else "angular_rate")
            except ValueError:
                raise ValueError(f"expected {expected}, got {value!r}") from None
    else:
        raise ValueError(f"expected {expected}, got {_show(value)}")
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"expected {expected} > 0, got {value!r}")
    return number


def _is_plain_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def format_density(value: float, triad: str) -> str:
    return f"{value:.6g} {DENSITY_UNIT[triad]}"


def _bool(v: _Validator, mapping: dict, path: tuple, default: bool = False) -> bool:
    value = mapping.get(path[-1], default)
    if value is None:
        return default
    if not isinstance(value, bool):
        raise v.fail(path, f"expected true or false, got {_show(value)}")
    return value


def parse_noise(v: _Validator, raw: Any, path: tuple, base_dir: Path | None,
                allow_run: bool = True) -> Noise:
    """``noise: {accelerometer: D, gyroscope: D}`` (a density or a list of three, x y z) or ``{from: RUN}``."""
    keys = ("accelerometer", "gyroscope", "from") if allow_run else ("accelerometer", "gyroscope")
    data = v.mapping(raw, path, keys)
    if "from" in data:
        if set(data) - {"from"}:
            raise v.fail(path, "expected either 'from: RUN' or the densities 'accelerometer' and 'gyroscope', "
                               "not both")
        run = data["from"]
        if not isinstance(run, str) or not run.strip():
            raise v.fail(path + ("from",), f"expected the path of a run directory, got {_show(run)}")
        run_path = Path(run)
        if not run_path.is_absolute() and base_dir is not None:
            run_path = base_dir / run_path
        try:
            return noise_from_run(run_path)
        except (InputError, ValueError, OSError) as exc:
            raise v.fail(path + ("from",), f"cannot take the noise from {run}: {exc}") from None
    out = {}
    for triad in TRIADS:
        if triad not in data:
            raise v.fail(path, f"missing required key {triad!r} (a noise density, or use 'from: RUN')")
        value = data[triad]
        values = value if isinstance(value, list) else [value] * 3
        if len(values) != 3:
            raise v.fail(path + (triad,), f"expected one density or a list of three (x, y, z), got a list of "
                                          f"{len(values)}")
        try:
            out[triad] = tuple(parse_density(x, triad) for x in values)
        except ValueError as exc:
            raise v.fail(path + (triad,), str(exc)) from None
    return Noise(out["accelerometer"], out["gyroscope"], "spec")


def noise_from_run(run_path: Path) -> Noise:
    """White noise densities of an earlier run's stops: the noise analysis of ``benchctl.calib.noise`` when this
    build has it, else the first differences of the stops (var(y[i+1] - y[i]) = 2 sigma^2, insensitive to a
    slow drift of the mean). A run of several DUTs needs the DUT's own directory."""
    from benchctl.recording import read_recording
    from benchctl.run_layout import dut_dirs, is_multi_run

    if is_multi_run(run_path):
        names = ", ".join(str(d) for _, d in dut_dirs(run_path))
        raise InputError(f"{run_path} holds several DUTs; expected one DUT's directory ({names})")
    recording = read_recording(run_path)
    fs = float(recording.sample_rate_hz)
    try:
        from benchctl.calib.noise import analyse_noise
    except ImportError:
        analyse_noise = None
    if analyse_noise is not None:
        analysis = analyse_noise(recording)
        if analysis is None:
            raise InputError(f"{run_path}: no stops long enough for the noise analysis")
        density = np.asarray(analysis.white_density, float)
    else:
        sums, count = np.zeros(6), 0
        for seg in recording.segments:
            if seg.kind not in ("stop", "pose"):
                continue
            sl = recording.segment_samples(seg)
            y = np.hstack([recording.accel[sl], recording.gyro[sl]])
            if len(y) < 8:
                continue
            d = np.diff(y, axis=0)
            sums += (d**2).sum(axis=0)
            count += len(d)
        if count == 0:
            raise InputError(f"{run_path}: no stops to take the noise from")
        density = np.sqrt(sums / count / 2.0) / math.sqrt(fs)
    if not np.all(np.isfinite(density) & (density > 0)):
        raise InputError(f"{run_path}: the stops give no usable noise density ({density.tolist()})")
    return Noise(tuple(density[:3]), tuple(density[3:]), f"run {run_path}")


def parse_targets(v: _Validator, raw: Any, path: tuple) -> tuple[Target, ...]:
    """``targets: {accelerometer: {scale, misalignment, bias}, gyroscope: {...}}``; at least one target."""
    data = v.mapping(raw, path, TRIADS)
    out = []
    for triad in TRIADS:
        if triad not in data or data[triad] is None:
            continue
        tp = path + (triad,)
        quantities = v.mapping(data[triad], tp, QUANTITIES)
        for quantity in QUANTITIES:
            if quantity not in quantities or quantities[quantity] is None:
                continue
            qp = tp + (quantity,)
            value = quantities[quantity]
            kind = TARGET_KIND[quantity][triad]
            if isinstance(value, list):
                n = len(ENTRIES[quantity])
                if len(value) != n:
                    raise v.fail(qp, f"expected one target (the {J_OF[quantity]} of the triad) or a list of {n} "
                                     f"({' '.join(ENTRIES[quantity])}), got a list of {len(value)}")
                for i, x in enumerate(value):
                    out.append(Target(triad, quantity, _target_value(v, x, qp + (i,), kind), i))
            else:
                out.append(Target(triad, quantity, _target_value(v, value, qp, kind)))
    if not out:
        raise v.fail(path, "expected at least one target (accelerometer or gyroscope scale, misalignment or bias)")
    return tuple(out)


def _target_value(v: _Validator, value: Any, path: tuple, kind: str) -> float:
    try:
        x = parse_quantity(value, kind)
    except ValueError as exc:
        raise v.fail(path, str(exc)) from None
    if not x > 0:
        raise v.fail(path, f"expected a 1-sigma target > 0, got {_show(value)}")
    return x


def parse_model(v: _Validator, raw: Any, path: tuple) -> Model:
    data = v.mapping(raw or {}, path, _MODEL_KEYS)
    return Model(**{k: _bool(v, data, path + (k,)) for k in _MODEL_KEYS})


def _parse_bench(v: _Validator, raw: Any) -> Bench:
    path = ("bench",)
    data = v.mapping(raw, path, _BENCH_KEYS, required=_BENCH_REQUIRED)
    positive = dict(check=lambda x: x > 0, check_text="a value > 0")
    nonneg = dict(check=lambda x: x >= 0, check_text="a time >= 0 s")
    orientations = data.get("orientations", list(AXES))
    if not isinstance(orientations, list) or not orientations:
        raise v.fail(path + ("orientations",), f"expected a non-empty list of IMU axes ({', '.join(AXES)}), got "
                                               f"{_show(orientations)}")
    for i, axis in enumerate(orientations):
        if axis not in AXES:
            raise v.fail(path + ("orientations", i), f"expected one of {', '.join(AXES)} (the IMU axis along the "
                                                     f"shaft), got {_show(axis)}")
    return Bench(
        max_rate_rad_s=v.quantity(data, path + ("max_rate",), "rate", **positive),
        max_accel_rad_s2=v.quantity(data, path + ("max_accel",), "accel", **positive),
        remount_s=v.quantity(data, path + ("remount",), "duration", **nonneg),
        settle_s=v.quantity(data, path + ("settle",), "duration", **nonneg),
        sample_rate_hz=v.quantity(data, path + ("sample_rate",), "frequency", **positive),
        orientations=tuple(dict.fromkeys(orientations)),
        max_segment_s=v.quantity(data, path + ("max_segment",), "duration", default=math.inf, **positive),
        max_run_s=v.quantity(data, path + ("max_run",), "duration", default=math.inf, **positive))


def _earth_rate_site(v: _Validator, raw_site: Any, model: Model) -> dict:
    """The procedure's site schema, with ``earth_rate`` from the model (one place says it)."""
    site_raw = v.mapping(raw_site or {}, ("site",), ("gravity", "latitude_deg", "shaft_azimuth_deg", "earth_rate"))
    if "earth_rate" in site_raw and site_raw["earth_rate"] is not None and site_raw["earth_rate"] != model.earth_rate:
        raise v.fail(("site", "earth_rate"), "the spec says whether the Earth rate is modelled in "
                                             "model.earth_rate; expected it there only (or the same value)")
    return _parse_site(v, {**site_raw, "earth_rate": model.earth_rate})


def parse_spec(doc: YamlDocument, base_dir: Path | None = None, default_name: str = "plan") -> PlanSpec:
    """Validate a loaded spec document (module docstring); relative run paths are taken from ``base_dir``."""
    v = _Validator(doc)
    data = v.mapping(doc.data, (), _TOP_KEYS, required=("format", "noise", "targets", "bench"))
    if data["format"] != FORMAT:
        raise v.fail(("format",), f"unknown format {data['format']!r}; expected {FORMAT!r}")
    name = v.text(data, ("name",), default=default_name) or default_name
    description = v.text(data, ("description",))
    model = parse_model(v, data.get("model"), ("model",))
    site = _earth_rate_site(v, data.get("site"), model)
    bench = _parse_bench(v, data["bench"])
    noise = parse_noise(v, data["noise"], ("noise",), base_dir)
    targets = parse_targets(v, data["targets"], ("targets",))
    methods, gauge = ("auto",), "symmetric"
    if data.get("solve") is not None:
        from benchctl.procedure import GAUGES, METHODS

        solve = v.mapping(data["solve"], ("solve",), ("methods", "gauge"))
        raw_methods = solve.get("methods", ["auto"])
        raw_methods = [raw_methods] if isinstance(raw_methods, str) else raw_methods
        if not isinstance(raw_methods, list) or not raw_methods:
            raise v.fail(("solve", "methods"), f"expected a non-empty list of {', '.join(METHODS)}")
        for j, method in enumerate(raw_methods):
            if method not in METHODS:
                raise v.fail(("solve", "methods", j), f"unknown method {method!r}; expected one of "
                                                      f"{', '.join(METHODS)}")
        methods = tuple(raw_methods)
        gauge = solve.get("gauge", "symmetric")
        if gauge not in GAUGES:
            raise v.fail(("solve", "gauge"), f"expected one of {', '.join(GAUGES)}, got {_show(gauge)}")
    limits = _parse_limits(v, data.get("limits")) if data.get("limits") is not None else None
    return PlanSpec(name=name, description=description, noise=noise, targets=targets, model=model, site=site,
                    bench=bench, methods=methods, gauge=gauge, limits=limits, limits_raw=data.get("limits"),
                    doc=doc)


def load_spec(path: str | os.PathLike) -> PlanSpec:
    """Read and validate a spec file; raises SpecError naming file, line and key."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SpecError(f"{path}: cannot read the plan spec ({exc.strerror})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise SpecError(f"{path}: {len(raw)} bytes; expected a plan spec of at most {MAX_FILE_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SpecError(f"{path}: expected UTF-8 text ({exc.reason} at byte {exc.start})") from None
    doc = YamlDocument(text, str(path), SpecError)
    spec = parse_spec(doc, base_dir=path.parent, default_name=path.stem)
    return PlanSpec(**{**spec.__dict__, "path": path, "sha256": hashlib.sha256(raw).hexdigest()})


# ============================================================================================== planned:
@dataclass(frozen=True)
class Planned:
    """A procedure's ``planned:`` section: the noise, targets, model and remount time it was planned for."""

    noise: Noise
    targets: tuple[Target, ...]
    model: Model
    remount_s: float
    spec: dict = field(default_factory=dict)  # {file, sha256} of the spec it came from


_PLANNED_KEYS = ("noise", "targets", "model", "remount", "spec")


def parse_planned(v: _Validator, raw: Any, path: tuple = ("planned",)) -> Planned:
    """The ``planned:`` section of a procedure (written by ``benchctl plan``)::

        planned:
          noise: {accelerometer: 1e-4 m/s^2/sqrt(Hz), gyroscope: 1e-4 rad/s/sqrt(Hz)}
          targets: {accelerometer: {scale: 1e-6}, gyroscope: {...}}     # optional, as in the spec
          model: {lever_arm: false, g_sensitivity: false}              # optional
          remount: 60 s                                                 # optional, default 0
          spec: {file: eol.plan.yaml, sha256: ...}                      # optional
    """
    data = v.mapping(raw, path, _PLANNED_KEYS, required=("noise",))
    noise = parse_noise(v, data["noise"], path + ("noise",), None, allow_run=False)
    targets = parse_targets(v, data["targets"], path + ("targets",)) if data.get("targets") is not None else ()
    model = parse_model(v, data.get("model"), path + ("model",))
    remount = v.quantity(data, path + ("remount",), "duration", default=0.0, check=lambda x: x >= 0,
                         check_text="a time >= 0 s")
    spec = v.mapping(data.get("spec") or {}, path + ("spec",), ("file", "sha256"))
    return Planned(noise=noise, targets=targets, model=model, remount_s=remount, spec=dict(spec))
