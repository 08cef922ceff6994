"""imucal's Ferraris session (mad-lab-fau/imucal, ``example_data/``): a CSV and its section list.

The CSV has the columns ``n_samples, gyr_x, gyr_y, gyr_z, acc_x, acc_y, acc_z`` (imucal's defaults: gyro deg/s,
accelerometer m/s^2; ``--units`` says otherwise). The section list (imucal's ``section_list.to_json()`` or
``.to_csv()``) gives sample index ranges, start inclusive, end exclusive:

- ``x_p, x_a, y_p, y_a, z_p, z_a``: static poses with that axis up (x_p: the accelerometer reads +g on x) or
  down. They become ``pose`` segments.
- ``x_rot, y_rot, z_rot``: a full turn about the vertical with that axis up, clockwise seen from above (imucal's
  ``expected_angle = -360`` deg, ``--angle-deg`` otherwise). They become ``rotation`` segments with that angle
  about +x, +y or +z.

Every section is checked against the data (the named axis carries gravity; the rotation turns about the named
axis the expected way), so a section list of another session is refused by name. By default the segments are
the list's, as imucal defines the experiment. With the detector (``--detect``), the static intervals outside the
listed sections become poses too, each listed rotation is widened to run from the end of the pose before it to
the start of the pose after it (rest adds no angle), and the motions between the other poses become rotations
of unknown angle. (In imucal's example session those extra poses read up to 0.009 m/s^2 differently from the
listed poses of the same orientation, under imucal's calibration as under benchctl's: the accelerometer drifts
over the session, and a fit of all the poses gives up some of the listed poses' fit for the others'.)
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from benchctl.errors import InputError
from benchctl.importers import DetectOptions, ImportedData
from benchctl.importers.text_table import read_table, required_columns
from benchctl.importers.units import convert, parse_units
from benchctl.recording import Segment

COLUMNS = ("gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z")
POSES = {"x_p": (0, +1), "x_a": (0, -1), "y_p": (1, +1), "y_a": (1, -1), "z_p": (2, +1), "z_a": (2, -1)}
ROTATIONS = {"x_rot": 0, "y_rot": 1, "z_rot": 2}
DEFAULT_UNITS = {"accelerometer": "m/s^2", "gyroscope": "deg/s"}
EXPECTED_ANGLE_DEG = -360.0  # imucal's FerrarisCalibration default: clockwise seen from above


def read_section_list(path: str | Path) -> dict[str, tuple[int, int]]:
    """imucal's section list (JSON ``{name: {start, end}}`` or CSV ``,start,end`` rows) -> {name: (start, end)}."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file; expected imucal's section list (JSON or CSV)")
    text = path.read_text(encoding="utf-8", errors="replace")
    if path.suffix.lower() == ".csv":
        raw = {}
        lines = text.splitlines()
        for lineno, line in enumerate(lines[1:], start=2):
            if not line.strip():
                continue
            fields = [f.strip() for f in line.split(",")]
            if len(fields) != 3:
                raise InputError(f"{path}:{lineno}: expected NAME,START,END, got {line.strip()!r}")
            raw[fields[0]] = {"start": fields[1], "end": fields[2], "_line": lineno}
    else:
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}:{exc.lineno}:{exc.colno}: not valid JSON: {exc.msg}") from None
        if not isinstance(raw, dict):
            raise InputError(f"{path}: expected a mapping {{section name: {{start, end}}}}, got {type(raw).__name__}")
    known = tuple(POSES) + tuple(ROTATIONS)
    sections = {}
    for name, item in raw.items():
        where = f"{path}:{item['_line']}" if isinstance(item, dict) and "_line" in item else f"{path}: {name}"
        if name not in known:
            raise InputError(f"{where}: unknown section {name!r}; expected imucal's Ferraris sections "
                             f"{', '.join(known)}")
        if not isinstance(item, dict) or "start" not in item or "end" not in item:
            raise InputError(f"{where}: expected {{start, end}} (sample indices), got {item!r}")
        try:
            start, end = int(item["start"]), int(item["end"])
        except (TypeError, ValueError):
            raise InputError(f"{where}: start and end must be integer sample indices, got "
                             f"{item['start']!r}, {item['end']!r}") from None
        if not 0 <= start < end:
            raise InputError(f"{where}: expected 0 <= start < end (sample indices, end exclusive), got "
                             f"{start}, {end}")
        sections[name] = (start, end)
    if not sections:
        raise InputError(f"{path}: no sections; expected imucal's Ferraris sections {', '.join(known)}")
    return sections


def read_imucal(session: str | Path, sections_path: str | Path, rate_hz: float, *, units: str | None = None,
                angle_deg: float = EXPECTED_ANGLE_DEG, detect: DetectOptions | None = None,
                gravity: float = 9.81) -> ImportedData:
    """imucal's session CSV and section list -> ImportedData (segments from the list; with ``detect``, the
    detector's poses around them as well)."""
    if not rate_hz > 0:
        raise InputError(f"--rate: expected the sample rate in Hz (> 0), got {rate_hz!r}")
    unit = parse_units(units, DEFAULT_UNITS)
    table = read_table(session, what="imucal's session (n_samples, gyr_x, ..., acc_z)")
    cols = required_columns(table, COLUMNS, "imucal")
    n = table.data.shape[0]
    if n < 2:
        raise InputError(f"{table.path}: {n} samples; expected a calibration session")
    if "n_samples" in table.header:
        index = table.data[:, table.column("n_samples")]
        step = np.diff(index)
        if np.any(step <= 0) or np.any(index != np.round(index)):
            row = int(np.flatnonzero((step <= 0) | (index[1:] != np.round(index[1:])))[0]) + 1
            raise InputError(f"{table.path}:{table.line_of_row(row)}, column {table.column('n_samples') + 1} "
                             f"(n_samples): expected increasing integer sample numbers, got {float(index[row])!r} after "
                             f"{float(index[row - 1])!r}")
        t = (index - index[0]) / rate_hz
    else:
        t = np.arange(n) / rate_hz
    gyro_raw, accel_raw = table.data[:, cols[:3]], table.data[:, cols[3:]]
    gyro, gyro_unit, gyro_conv = convert("gyroscope", gyro_raw, unit["gyroscope"])
    accel, accel_unit, accel_conv = convert("accelerometer", accel_raw, unit["accelerometer"])

    sections = read_section_list(sections_path)
    listed = _check_sections(sections, accel, gyro, rate_hz, angle_deg, n, Path(sections_path))
    data = ImportedData(
        source="imucal", files=[table.path, Path(sections_path)], t=t, accel=accel, gyro=gyro,
        sample_rate_hz=float(rate_hz), units={"accelerometer": accel_unit, "gyroscope": gyro_unit},
        conversions={k: v for k, v in (("gyroscope", gyro_conv), ("accelerometer", accel_conv)) if v},
        details={"rotation_angle_deg": float(angle_deg)})
    segments = [seg for _, seg in listed]
    stands_for = {seg: seg for seg in segments}
    if detect is not None:
        try:
            detection = detect.run(data, gravity)
        except InputError as exc:
            data.notes.append(f"poses from the section list only ({exc})")
        else:
            segments, stands_for = _merge(segments, detection.segments, detection.min_pose_s)
            data.detection = detection
    data.segments, data.source_segments = segments, True
    data.details["sections"] = {name: {"start_sample": sections[name][0], "end_sample": sections[name][1],
                                       "segment": segments.index(stands_for[seg])} for name, seg in listed}
    return data


def _check_sections(sections, accel, gyro, rate_hz, angle_deg, n, path) -> list[tuple[str, Segment]]:
    """Each listed section against the data; returns (name, segment) in time order."""
    out = []
    for name, (start, end) in sections.items():
        if end > n:
            raise InputError(f"{path}: {name}: end = {end} is beyond the session's {n} samples; expected the "
                             "section list of this session")
        t0, t1 = start / rate_hz, (end - 1) / rate_hz
        if name in POSES:
            axis, sign = POSES[name]
            mean = accel[start:end].mean(axis=0)
            k = int(np.argmax(np.abs(mean)))
            if k != axis or np.sign(mean[k]) != sign:
                got = "+-"[int(mean[k] < 0)] + "xyz"[k]
                raise InputError(f"{path}: {name}: the accelerometer reads {_vec(mean)} there, gravity along {got}; "
                                 f"expected it along {'+-'[sign < 0]}{'xyz'[axis]} (imucal's {name}); expected the "
                                 "section list of this session")
            out.append((name, Segment(None, "pose", t0, t1)))
        else:
            axis = ROTATIONS[name]
            turned = np.degrees(gyro[start:end].sum(axis=0) / rate_hz)  # raw, bias included: a check only
            k = int(np.argmax(np.abs(turned)))
            if k != axis or np.sign(turned[k]) != np.sign(angle_deg) or not 0.5 < turned[k] / angle_deg < 1.5:
                raise InputError(f"{path}: {name}: the gyro turns {_vec(turned, '.0f')} deg there; expected about "
                                 f"{angle_deg:g} deg about {'xyz'[axis]} (imucal's {name}; --angle-deg for "
                                 "another angle or sense)")
            out.append((name, Segment(None, "rotation", t0, t1, angle=math.radians(angle_deg),
                                      axis=tuple(float(i == axis) for i in range(3)))))
    out.sort(key=lambda item: item[1].start)
    for (na, a), (nb, b) in zip(out, out[1:]):
        if b.start <= a.end:
            raise InputError(f"{path}: {nb} overlaps {na}; expected disjoint sections")
    return out


def _vec(v, fmt=".3g") -> str:
    return "[" + ", ".join(format(x, fmt) for x in v) + "]"


def _merge(listed: list[Segment], found: list[Segment], min_pose_s: float) -> tuple[list[Segment], dict]:
    """The listed sections with the detector's poses around them (module docstring); also where each listed
    segment went (listed segment -> the segment that stands for it)."""
    rotations = [s for s in listed if s.kind == "rotation"]
    poses = [s for s in listed if s.kind == "pose"]
    for p in (s for s in found if s.kind == "pose"):
        if any(p.start <= q.end and q.start <= p.end for q in poses):
            continue  # the listed pose stands for this static interval
        pieces = [(p.start, p.end)]
        for r in rotations:  # a detected pose never reaches into a listed rotation
            pieces = [(a2, b2) for a, b in pieces for a2, b2 in ((a, min(b, r.start)), (max(a, r.end), b))
                      if b2 - a2 >= min_pose_s]
        poses += [Segment(None, "pose", a, b) for a, b in pieces]
    poses.sort(key=lambda s: s.start)
    widened: dict[Segment, Segment] = {}
    unknown = []
    for prev, nxt in zip(poses, poses[1:]):
        inside = [r for r in rotations if prev.end <= r.start and r.end <= nxt.start]
        if len(inside) == 1:  # from the pose before to the pose after: the rest at its ends turns by nothing
            widened[inside[0]] = Segment(None, "rotation", prev.end, nxt.start, angle=inside[0].angle,
                                         axis=inside[0].axis)
        elif not inside:
            unknown.append(Segment(None, "rotation", prev.end, nxt.start))
    segments = sorted(poses + unknown + [widened.get(r, r) for r in rotations], key=lambda s: s.start)
    return segments, {s: widened.get(s, s) for s in listed}
