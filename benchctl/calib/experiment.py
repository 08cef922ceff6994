"""The one description of a calibration experiment that every solver and the Cramer-Rao bound read.

An :class:`Experiment` is what a solver needs to know about a run, whatever wrote it (benchctl's runner, the
simulator, an importer of another bench's data) or a planned procedure that has not run yet:

* the samples: t (s, the IMU's clock), raw accel f' (m/s^2) and gyro w' (rad/s); none for a plan;
* the segments (:class:`ExperimentSegment`), each of a kind of DESIGN.md sections 4 and 8: ``stop`` and
  ``spin`` of a turntable mounting, ``pose`` (static, orientation unknown) and ``rotation`` (the motion between
  two poses, any rate profile), with its sample slice, commanded rate, and a rotation's angle and axis when
  known; for a plan the planned number of samples and table angle;
* the mountings (labels in order of first appearance, with the nominal IMU axis along the shaft when a plan
  gives it);
* the site and shaft geometry (:class:`SiteGeometry`): gravity, a horizontal or vertical shaft, latitude, shaft
  azimuth and the Earth rate in the local level frame n (ENU, DESIGN.md section 3).

Build one with :func:`as_experiment` (a recording, anything shaped like one, or an Experiment, which is passed
through) or :func:`experiment_from_procedure`. The arrays are the recording's own (no copies).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

EARTH_RATE_RAD_S = 7.292115e-5
SEGMENT_KINDS = ("stop", "spin", "pose", "rotation")
TURNTABLE_KINDS = ("stop", "spin")  # the turntable protocol of the spectral, Kalman and batch solvers
MIN_REVOLUTIONS = 2.0  # the shortest spin (turns) whose rate the spectral method resolves against the DC term
SHAFTS = ("horizontal", "vertical")


class NotObservable(ValueError):
    """The experiment cannot determine some parameters (or a solver cannot use its plan); the message says
    which and why."""


def _field(obj, name, default=None):
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


# ----------------------------------------------------------------------------------------------- geometry
def shaft_nav(azimuth_deg: float, sin_beta: float = 0.0, cos_beta: float | None = None) -> np.ndarray:
    """The shaft axis s1 in ENU: azimuth in degrees clockwise from North, elevation beta given by its sine
    (and cosine; default sqrt(1 - sin^2)) (DESIGN.md 3)."""
    a = np.radians(azimuth_deg)
    cb = np.sqrt(1 - sin_beta**2) if cos_beta is None else cos_beta
    return np.array([cb * np.sin(a), cb * np.cos(a), sin_beta])


def stand_to_nav(azimuth_deg: float, sin_beta: float, cos_beta: float | None = None) -> np.ndarray:
    """C_ns: the stand frame's columns s1 (along the shaft), s2 (in the vertical plane through it, up) and
    s3 = s1 x s2 in ENU."""
    a = np.radians(azimuth_deg)
    cb = np.sqrt(1 - sin_beta**2) if cos_beta is None else cos_beta
    s1 = shaft_nav(azimuth_deg, sin_beta, cb)
    s2 = np.array([-sin_beta * np.sin(a), -sin_beta * np.cos(a), cb])
    return np.column_stack([s1, s2, np.cross(s1, s2)])


def earth_rate_nav(site) -> np.ndarray:
    """The Earth rate in ENU (rad/s) at a site, zero when the site does not model it."""
    if not getattr(site, "earth_rate", False):
        return np.zeros(3)
    lat = np.radians(site.latitude_deg or 0.0)
    return EARTH_RATE_RAD_S * np.array([0.0, np.cos(lat), np.sin(lat)])


def stand_earth_rate(latitude_deg: float, azimuth_deg: float, tilt_rad: float) -> np.ndarray:
    """Earth rate in the stand frame s (s1 along the shaft, s2 in the vertical plane), rad/s."""
    lat = np.radians(latitude_deg)
    C_ns = stand_to_nav(azimuth_deg, np.sin(tilt_rad), np.cos(tilt_rad))
    return C_ns.T @ (EARTH_RATE_RAD_S * np.array([0.0, np.cos(lat), np.sin(lat)]))


@dataclass
class SiteGeometry:
    """Where the bench stands: gravity (m/s^2), the shaft (``horizontal``: the turntable protocol; ``vertical``:
    a table spinning about the local vertical), and for the Earth rate the latitude (deg) and the shaft azimuth
    (deg clockwise from North of s1); ``earth_rate`` says whether solvers model it (DESIGN.md 3)."""

    gravity: float = 9.81
    earth_rate: bool = False
    latitude_deg: float = 0.0
    shaft_azimuth_deg: float = 0.0
    shaft: str = "horizontal"

    def earth_rate_nav(self) -> np.ndarray:
        """The Earth rate in ENU (rad/s), zero when not modelled."""
        return earth_rate_nav(self)

    def u_s(self, tilt_rad: float) -> np.ndarray:
        """The Earth rate in the stand frame at shaft elevation ``tilt_rad`` (rad/s), zero when not modelled."""
        if not self.earth_rate:
            return np.zeros(3)
        return stand_earth_rate(self.latitude_deg, self.shaft_azimuth_deg, tilt_rad)

    def vertical_earth_rate(self) -> float:
        """The Earth rate's component along the local vertical (rad/s), zero when not modelled."""
        return EARTH_RATE_RAD_S * np.sin(np.radians(self.latitude_deg)) if self.earth_rate else 0.0


def site_of(source) -> SiteGeometry:
    """The site geometry of a recording, procedure or simulator (anything with a ``site`` attribute or key,
    itself an object or a mapping); missing fields take DESIGN.md's defaults (9.81 m/s^2, Earth rate off,
    horizontal shaft)."""
    if isinstance(source, Experiment):
        return source.site
    site = _field(source, "site")
    if site is None:
        return SiteGeometry()
    gravity = _field(site, "gravity", None)
    if gravity is None:
        gravity = _field(site, "gravity_m_s2", 9.81)
    shaft = _field(site, "shaft", None) or "horizontal"
    if shaft not in SHAFTS:
        raise ValueError(f"site.shaft: expected 'horizontal' or 'vertical', got {shaft!r}")
    return SiteGeometry(gravity=float(gravity), earth_rate=bool(_field(site, "earth_rate", False)),
                        latitude_deg=float(_field(site, "latitude_deg", 0.0) or 0.0),
                        shaft_azimuth_deg=float(_field(site, "shaft_azimuth_deg", 0.0) or 0.0), shaft=shaft)


# ----------------------------------------------------------------------------------------------- segments
@dataclass(frozen=True)
class ExperimentSegment:
    """One segment. index: its position in the recording's (or plan's) list. kind: stop, spin, pose or
    rotation. mounting: the recording's mounting label (None for a pose or rotation without one). start, end:
    s on the IMU clock (a plan's virtual clock). samples: slice into the experiment's arrays (empty for a
    plan); n: its number of samples. rate: commanded table rate (rad/s) of a spin. angle: a rotation's known
    angle (rad, right-handed about ``axis``), None when unknown. axis: a rotation's axis in the IMU frame (unit
    vector), None when unknown. table_angle: the table angle (rad) at the first sample, from the plan or the
    table feedback, None when unknown."""

    index: int
    kind: str
    mounting: int | None
    start: float
    end: float
    samples: slice
    n: int
    rate: float | None = None
    angle: float | None = None
    axis: np.ndarray | None = None
    table_angle: float | None = None

    def describe(self) -> str:
        where = f"mounting {self.mounting}, " if self.mounting is not None else ""
        return f"segment {self.index + 1} ({where}{self.kind} {self.start:g}-{self.end:g} s)"


@dataclass
class Experiment:
    """Samples, segments, mountings and site of one run or plan (module docstring).

    The attribute names of a recording (t, accel, gyro, segments, site, sample_rate_hz, path, meta, table,
    segment_samples, mounting_samples, mountings) are kept, so a solver written for a recording reads an
    Experiment unchanged."""

    segments: list[ExperimentSegment]
    site: SiteGeometry
    sample_rate_hz: float
    t: np.ndarray | None = None
    accel: np.ndarray | None = None
    gyro: np.ndarray | None = None
    table: np.ndarray | None = None  # (M,3): t, angle_rad (unwrapped), rate_rad_s
    path: Path | str = "<memory>"
    meta: dict = field(default_factory=dict)
    mounting_axes: dict = field(default_factory=dict)  # mounting label -> nominal IMU axis along the shaft
    planned: bool = False  # built from a procedure: times and counts only, no samples

    # -- the recording's interface ---------------------------------------------------------------------
    def segment_samples(self, seg: ExperimentSegment) -> slice:
        """Indices of the samples of ``seg`` (its ``samples``)."""
        return seg.samples

    def mounting_samples(self, mounting) -> slice:
        """All samples of one mounting, from its first segment's start to its last segment's end (ramps
        included)."""
        segs = [s for s in self.segments if s.mounting == mounting]
        if not segs:
            raise KeyError(f"{self.path}: no segments of mounting {mounting}; mountings are {self.mountings}")
        lo = int(np.searchsorted(self.t, min(s.start for s in segs), side="left"))
        hi = int(np.searchsorted(self.t, max(s.end for s in segs), side="right"))
        return slice(lo, hi)

    @property
    def mountings(self) -> list:
        """Mounting labels in order of first appearance (poses and rotations without one are not counted)."""
        return list(dict.fromkeys(s.mounting for s in self.segments if s.mounting is not None))

    # -- queries ---------------------------------------------------------------------------------------
    def samples(self, seg: ExperimentSegment):
        """(t, accel, gyro) of one segment."""
        sl = seg.samples
        return self.t[sl], self.accel[sl], self.gyro[sl]

    def sample_times(self, seg: ExperimentSegment) -> np.ndarray:
        """Sample times (s) of a segment: the recorded ones, or for a plan the planned grid from its start."""
        if self.planned:
            return seg.start + np.arange(seg.n) / self.sample_rate_hz
        return self.t[seg.samples]

    def kinds(self) -> set[str]:
        return {s.kind for s in self.segments}

    def require_turntable(self, method: str) -> None:
        """Refuse, naming what does not fit, a plan that is not the turntable protocol of stops and spins about
        a horizontal shaft (what the spectral, Kalman and batch solvers model)."""
        other = [s for s in self.segments if s.kind not in TURNTABLE_KINDS]
        if other:
            raise NotObservable(
                f"{other[0].describe()}: the {method} solver models the turntable protocol (stops and spins of "
                f"numbered mountings); this recording has {len(other)} pose/rotation segment(s): use "
                "--method multipos (or auto)")
        if self.site.shaft != "horizontal":
            raise NotObservable(
                f"site.shaft is {self.site.shaft}: the {method} solver needs a horizontal shaft (a table spinning "
                "about the vertical gives no gravity modulation): use --method multipos (or auto)")

    def table_angle_at(self, t: np.ndarray) -> np.ndarray | None:
        """Table angle (rad, unwrapped) at times ``t`` from the table feedback, None without it or outside it."""
        if self.table is None or len(self.table) < 2:
            return None
        t = np.asarray(t, float)
        tt = self.table[:, 0]
        if np.min(t) < tt[0] or np.max(t) > tt[-1]:
            return None
        return np.interp(t, tt, self.table[:, 1])


def as_experiment(source) -> Experiment:
    """The experiment of a recording (benchctl.recording.Recording, or anything with t, accel, gyro and
    segments carrying kind, start, end[, mounting, rate, angle, axis], objects or mappings), passed through
    when it already is one."""
    if isinstance(source, Experiment):
        return source
    t = np.asarray(source.t, float)
    accel, gyro = np.asarray(source.accel, float), np.asarray(source.gyro, float)
    has_slicer = hasattr(source, "segment_samples")
    table = _field(source, "table", None)
    if table is not None:
        table = np.array(table, float)
        if len(table) > 1:
            table[:, 1] = np.unwrap(table[:, 1])
    segments = []
    for i, seg in enumerate(source.segments):
        kind = _field(seg, "kind")
        if has_slicer:
            sl = source.segment_samples(seg)
        else:
            start, end = float(_field(seg, "start")), float(_field(seg, "end"))
            sl = slice(int(np.searchsorted(t, start - 1e-9, "left")), int(np.searchsorted(t, end + 1e-9, "right")))
        axis = _field(seg, "axis", None)
        segments.append(ExperimentSegment(
            index=i, kind=kind, mounting=_field(seg, "mounting"), start=float(_field(seg, "start")),
            end=float(_field(seg, "end")), samples=sl, n=sl.stop - sl.start, rate=_field(seg, "rate", None),
            angle=_field(seg, "angle", None), axis=None if axis is None else np.asarray(axis, float)))
    fs = _field(source, "sample_rate_hz", None)
    if not fs:
        fs = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    meta = _field(source, "meta", None)
    exp = Experiment(segments=segments, site=site_of(source), sample_rate_hz=float(fs), t=t, accel=accel,
                     gyro=gyro, table=table, path=_field(source, "path", "<memory>"),
                     meta=meta if isinstance(meta, dict) else {})
    if table is not None:
        exp.segments = [_with_table_angle(exp, s) for s in exp.segments]
    return exp


def _with_table_angle(exp: Experiment, seg: ExperimentSegment) -> ExperimentSegment:
    if seg.n == 0:
        return seg
    angle = exp.table_angle_at(exp.t[seg.samples.start:seg.samples.start + 1])
    if angle is None:
        return seg
    return ExperimentSegment(**{**seg.__dict__, "table_angle": float(angle[0])})


def experiment_from_procedure(procedure) -> Experiment:
    """The planned experiment of a procedure (benchctl.procedure.Procedure, or anything with sample_rate_hz,
    site and mountings of steps with duration_s, settle_s[, rate_rad_s, accel_rad_s2]): per step one segment
    of the samples a recorder keeps of its hold, on a virtual clock, with the table angle carried through
    every ramp, settle and hold (each mounting starting at rest at angle 0; constant-acceleration ramps)."""
    fs = float(procedure.sample_rate_hz)
    segments, axes = [], {}
    clock = 0.0
    for p, mounting in enumerate(procedure.mountings):
        label = p + 1
        axes[label] = getattr(mounting, "axis", None)
        angle, rate, accel = 0.0, 0.0, 1.0
        for step in mounting.steps:
            kind = getattr(step, "kind", "spin" if hasattr(step, "rate_rad_s") else "stop")
            target = float(step.rate_rad_s) if kind == "spin" else 0.0
            if kind == "spin":
                accel = float(getattr(step, "accel_rad_s2", accel))
            if target != rate:
                angle += 0.5 * (rate + target) * abs(target - rate) / accel  # constant-acceleration ramp
                clock += abs(target - rate) / accel
            rate = target
            settle = float(getattr(step, "settle_s", 0.0))
            angle += rate * settle
            clock += settle
            n = int(round(float(step.duration_s) * fs))  # samples a recorder keeps of the hold
            segments.append(ExperimentSegment(
                index=len(segments), kind=kind, mounting=label, start=clock, end=clock + float(step.duration_s),
                samples=slice(0, 0), n=n, rate=rate if kind == "spin" else None, table_angle=angle))
            angle += rate * float(step.duration_s)
            clock += float(step.duration_s)
    return Experiment(segments=segments, site=site_of(procedure), sample_rate_hz=fs,
                      path=getattr(procedure, "path", None) or "<procedure>", mounting_axes=axes, planned=True)


# ----------------------------------------------------------------------------------------------- multi-position view
@dataclass(frozen=True)
class Motion:
    """The motion from one static interval to the next (multi-position view, :func:`poses_and_motions`).

    samples: the gyro samples to integrate, from the last sample of the pose ``before`` to the first of the
    pose ``after`` (indices into the poses list; None where the motion does not start or end at a pose).
    angle: its known angle (rad, right-handed about ``axis``; from the segment or the table feedback), None
    when unknown. axis: the nominal axis in the IMU frame when the segment gives it. fixed_axis: the IMU turns
    about an axis fixed in it (a turntable's shaft; a rotation given an angle or an axis). about_vertical: that
    axis is the local vertical (a vertical shaft). mounting: the turntable mounting, when it has one. segment:
    the rotation or spin it comes from (for a turntable: the spin between two stops, or None for a stop-to-stop
    move without a steady spin)."""

    samples: slice
    before: int | None
    after: int | None
    angle: float | None = None
    axis: np.ndarray | None = None
    fixed_axis: bool = False
    about_vertical: bool = False
    mounting: int | None = None
    segment: ExperimentSegment | None = None

    def describe(self, exp: "Experiment") -> str:
        t0, t1 = exp.t[self.samples.start], exp.t[self.samples.stop - 1]
        what = self.segment.describe() if self.segment is not None else "motion"
        return f"{what}, integrated over {t0:g}-{t1:g} s"


def _continuous(exp: Experiment, lo: int, hi: int) -> bool:
    """Whether samples lo..hi (inclusive) have no gap longer than 1.5 sample intervals."""
    if hi <= lo:
        return False
    return bool(np.max(np.diff(exp.t[lo:hi + 1])) <= 1.5 / exp.sample_rate_hz)


def poses_and_motions(exp: Experiment) -> tuple[list[ExperimentSegment], list[Motion]]:
    """The experiment as static poses and the motions between them (the multi-position view).

    Poses: every ``pose`` and ``stop`` segment, in time order. Motions: every ``rotation`` segment, linked to
    the pose that ends where it starts and the pose that starts where it ends (samples continuous across);
    and, for turntable mountings, the move from each stop to the next stop of the same mounting (ramps and
    spin included, continuous samples) or a spin that does not lie between two stops. On a vertical shaft
    every motion turns about the vertical; a turntable's motion is about its fixed shaft. The angle is the
    segment's, else the table feedback's over the motion when the recording has it."""
    if exp.planned:
        raise ValueError("poses_and_motions needs recorded samples, not a plan")
    order = sorted(exp.segments, key=lambda s: (s.start, s.index))
    poses = [s for s in order if s.kind in ("pose", "stop") and s.n > 0]
    pose_at = {s.index: i for i, s in enumerate(poses)}
    vertical = exp.site.shaft == "vertical"
    motions: list[Motion] = []

    def table_angle(lo: int, hi: int) -> float | None:
        a = exp.table_angle_at(exp.t[[lo, hi]])
        return None if a is None else float(a[1] - a[0])

    def neighbour(pos: int, step: int, seg_lo: int, seg_hi: int):
        """The pose adjacent to order[pos] on one side whose samples join it without a gap."""
        j = pos + step
        if not 0 <= j < len(order) or order[j].kind not in ("pose", "stop") or order[j].n == 0:
            return None
        p = order[j]
        lo, hi = (p.samples.stop - 1, seg_lo) if step < 0 else (seg_hi, p.samples.start)
        # adjacent: the pose ends where the motion starts (or starts where it ends), within a sample interval
        if hi - lo <= 1 and (hi == lo or _continuous(exp, lo, hi)):
            return pose_at[p.index]
        return None

    used_spins = set()
    # turntable: stop to next stop of the same mounting
    for m in exp.mountings:
        stops = [s for s in poses if s.mounting == m and s.kind == "stop"]
        for a, b in zip(stops, stops[1:]):
            lo, hi = a.samples.stop - 1, b.samples.start
            if not _continuous(exp, lo, hi):
                continue
            spins = [s for s in exp.segments if s.kind == "spin" and s.mounting == m and a.end <= s.start
                     and s.end <= b.start]
            used_spins.update(s.index for s in spins)
            motions.append(Motion(slice(lo, hi + 1), pose_at[a.index], pose_at[b.index], table_angle(lo, hi),
                                  None, True, vertical, m, spins[0] if len(spins) == 1 else None))
    for pos, seg in enumerate(order):
        if seg.n < 2 or seg.kind == "spin" and seg.index in used_spins:
            continue
        if seg.kind not in ("rotation", "spin"):
            continue
        lo, hi = seg.samples.start, seg.samples.stop - 1
        before, after = neighbour(pos, -1, lo, hi), neighbour(pos, +1, lo, hi)
        if before is not None:
            lo = poses[before].samples.stop - 1
        if after is not None:
            hi = poses[after].samples.start
        angle = seg.angle if seg.angle is not None else table_angle(lo, hi)
        turntable = seg.kind == "spin"
        fixed = turntable or vertical or seg.angle is not None or seg.axis is not None
        motions.append(Motion(slice(lo, hi + 1), before, after, angle, seg.axis, fixed, vertical, seg.mounting,
                              seg))
    motions.sort(key=lambda mo: mo.samples.start)
    return poses, motions
