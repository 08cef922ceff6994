"""The run directory, format ``benchctl-recording/1`` (DESIGN.md section 4): writer and reader.

A run directory *is* the recording and is written while the run happens::

    RUN/run.yaml       metadata and segments, replaced atomically (tmp + os.replace) whenever it changes
    RUN/imu.csv        t, ax, ay, az, gx, gy, gz[, optional columns]; appended and flushed per batch
    RUN/table.csv      t, angle_rad, rate_rad_s (optional)
    RUN/journal.jsonl  one JSON object per event, flushed

Floats are written with Python's shortest round-trip ``repr``, so a recording reads back bit for bit.
The reader refuses malformed input with ``file:line`` (and the column or key) and what was expected; it never
refuses a missing optional key or an unknown extra key or column.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
import threading
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

from benchctl.errors import InputError
from benchctl.yamlpos import YamlDocument

FORMAT = "benchctl-recording/1"
REQUIRED_COLUMNS = ("t", "ax", "ay", "az", "gx", "gy", "gz")
TABLE_COLUMNS = ("t", "angle_rad", "rate_rad_s")
INTEGER_COLUMNS = ("counter", "status")  # optional columns read back as int64 when every value is integral
GRAVITY_RANGE = (9.7, 9.9)  # m/s^2: the local gravity anywhere a bench stands (a value outside is a unit slip)
MAX_TABLE_RATE_RAD_S = 1000.0  # a segment's commanded rate beyond this is no turntable's (a unit slip, a typo)
SEGMENT_KINDS = ("stop", "spin", "pose", "rotation")
MOUNTED_KINDS = ("stop", "spin")  # the turntable protocol's kinds: these need their mounting number
SHAFT_DIRECTIONS = ("horizontal", "vertical")
AXIS_NAMES = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
              "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0)}


class RecordingError(InputError):
    """A run directory that does not follow ``benchctl-recording/1``; the message says where and what."""


@dataclass(frozen=True)
class Segment:
    """An interval of the recording on the IMU clock (DESIGN.md sections 4 and 8).

    kind: ``stop`` (table at rest) or ``spin`` (table at ``rate``, rad/s) of one turntable mounting; ``pose``
    (static, orientation unknown) or ``rotation`` (the motion between two poses, any rate profile: its samples
    run continuously from the end of the pose before it to the start of the pose after it).
    start, end: s. mounting: an integer group, required for stop and spin, optional (None) for pose and rotation.
    rate: commanded table rate (rad/s) for a spin, None otherwise. angle: a rotation's known angle (rad, signed,
    right-handed about ``axis``), None when unknown. axis: a rotation's axis in the IMU frame (unit 3-vector),
    None when unknown.
    """

    mounting: int | None
    kind: str
    start: float
    end: float
    rate: float | None = None
    angle: float | None = None
    axis: tuple[float, float, float] | None = None

    def __post_init__(self):
        if self.axis is not None:
            object.__setattr__(self, "axis", axis_vector(self.axis))

    def to_yaml(self) -> dict:
        out: dict[str, Any] = {}
        if self.mounting is not None:
            out["mounting"] = int(self.mounting)
        out.update(kind=self.kind, start=float(self.start), end=float(self.end))
        if self.rate is not None:
            out["rate"] = float(self.rate)
        if self.angle is not None:
            out["angle"] = float(self.angle)
        if self.axis is not None:
            out["axis"] = [float(a) for a in self.axis]
        return out


def axis_vector(axis: Any) -> tuple[float, float, float]:
    """A rotation axis as a unit 3-vector: from ``+x ... -z`` or any non-zero finite 3-vector (normalised).
    Raises ValueError saying what was expected."""
    if isinstance(axis, str):
        if axis.strip() not in AXIS_NAMES:
            raise ValueError(f"expected one of {', '.join(AXIS_NAMES)} or a 3-vector, got {axis!r}")
        return AXIS_NAMES[axis.strip()]
    try:
        ok = len(axis) == 3 and all(_is_number(a) or isinstance(a, np.number) for a in axis)
    except TypeError:
        ok = False
    vec = np.asarray(axis, dtype=np.float64) if ok else None
    norm = float(np.linalg.norm(vec)) if ok else 0.0
    if not ok or not np.all(np.isfinite(vec)) or norm == 0.0:
        raise ValueError(f"expected one of {', '.join(AXIS_NAMES)} or a non-zero 3-vector [x, y, z] in the IMU "
                         f"frame, got {axis!r}")
    return tuple(float(a) for a in vec / norm)


@dataclass(frozen=True)
class Site:
    """Where the bench stands: gravity (m/s^2), latitude (deg), shaft azimuth (deg clockwise from North of s1),
    whether solvers model the Earth rate (DESIGN.md section 3), and whether the table's shaft is ``horizontal``
    (the turntable protocol, default) or ``vertical`` (DESIGN.md section 8)."""

    gravity: float = 9.81
    latitude_deg: float | None = None
    shaft_azimuth_deg: float | None = None
    earth_rate: bool = False
    shaft: str = "horizontal"


@dataclass
class Recording:
    """A run directory loaded into arrays. t: (N,) s; accel: (N,3) raw f' (m/s^2); gyro: (N,3) raw w' (rad/s)."""

    path: Path
    meta: dict
    t: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    extra: dict[str, np.ndarray]
    segments: list[Segment]
    sample_rate_hz: float
    site: Site = field(default_factory=Site)
    table: np.ndarray | None = None  # (M,3): t, angle_rad, rate_rad_s from table.csv, when present

    def segment_samples(self, seg: Segment) -> slice:
        """Indices of the samples with ``seg.start <= t <= seg.end``."""
        lo = int(np.searchsorted(self.t, seg.start, side="left"))
        hi = int(np.searchsorted(self.t, seg.end, side="right"))
        return slice(lo, hi)

    def mounting_samples(self, mounting: int) -> slice:
        """All samples of one mounting, from its first segment's start to its last segment's end (ramps
        included)."""
        segs = [s for s in self.segments if s.mounting == mounting]
        if not segs:
            raise KeyError(f"{self.path}: no segments of mounting {mounting}; mountings are "
                           f"{sorted({s.mounting for s in self.segments})}")
        lo = int(np.searchsorted(self.t, min(s.start for s in segs), side="left"))
        hi = int(np.searchsorted(self.t, max(s.end for s in segs), side="right"))
        return slice(lo, hi)

    @property
    def mountings(self) -> list[int]:
        """Mounting numbers in order of first appearance (poses and rotations without one are not counted)."""
        return list(dict.fromkeys(s.mounting for s in self.segments if s.mounting is not None))


# ============================================================================================== reader
def read_recording(path: str | os.PathLike, *, segments_required: bool = True) -> Recording:
    """Load a run directory (or the path of its ``run.yaml``), validating it fully. ``segments_required=False``
    reads a recording that has no ``segments`` key yet (``benchctl segment`` finds them)."""
    path = Path(path)
    run_dir = path.parent if path.name == "run.yaml" else path
    yaml_path = run_dir / "run.yaml"
    if not yaml_path.is_file():
        raise RecordingError(f"{yaml_path}: no such file; expected a {FORMAT} run directory with run.yaml")
    doc = YamlDocument.from_file(yaml_path, RecordingError, what="run.yaml")
    meta = doc.data
    if not isinstance(meta, dict):
        raise doc.error((), f"expected a mapping with keys format, sample_rate_hz, segments, got "
                            f"{type(meta).__name__}")
    _check_format(doc, meta)
    rate = _number(doc, meta, ("sample_rate_hz",), positive=True)
    site = _site(doc, meta)
    if "segments" not in meta and segments_required:
        raise doc.error((), "missing required key 'segments' (a list of {mounting, kind, start, end[, rate]})")
    segments = _segments(doc, meta.get("segments"))

    imu_path = run_dir / "imu.csv"
    if not imu_path.is_file():
        raise RecordingError(f"{imu_path}: no such file; expected the IMU samples ({', '.join(REQUIRED_COLUMNS)})")
    columns, data, text_columns = _read_csv(imu_path, REQUIRED_COLUMNS)
    t = data[:, 0].copy()
    _check_time(imu_path, t)
    extra: dict[str, np.ndarray] = {}
    for j, name in enumerate(columns[len(REQUIRED_COLUMNS):], start=len(REQUIRED_COLUMNS)):
        if name in text_columns:
            extra[name] = text_columns[name]
            continue
        col = data[:, j].copy()
        if name in INTEGER_COLUMNS and np.all(np.isfinite(col)) and np.all(col == np.round(col)):
            col = col.astype(np.int64)
        extra[name] = col
    _check_segments_in_data(doc, segments, t, imu_path)

    table = None
    table_path = run_dir / "table.csv"
    if table_path.is_file():
        _, tdata, _ = _read_csv(table_path, TABLE_COLUMNS)
        table = tdata[:, :3].copy()
    return Recording(path=run_dir, meta=meta, t=t, accel=data[:, 1:4].copy(), gyro=data[:, 4:7].copy(),
                     extra=extra, segments=segments, sample_rate_hz=rate, site=site, table=table)


def _check_format(doc: YamlDocument, meta: dict) -> None:
    if "format" not in meta:
        raise doc.error((), f"missing required key 'format' (expected {FORMAT!r})")
    if meta["format"] != FORMAT:
        raise doc.error(("format",), f"unknown format {meta['format']!r}; expected {FORMAT!r}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(doc: YamlDocument, mapping: dict, path: tuple, *, positive: bool = False,
            required: bool = True, default: float | None = None) -> float | None:
    key = path[-1]
    if key not in mapping:
        if required:
            raise doc.error(path[:-1], f"missing required key {key!r} (a number)")
        return default
    value = mapping[key]
    if value is None and not required:
        return default
    if not _is_number(value) or not math.isfinite(value):
        raise doc.error(path, f"expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise doc.error(path, f"expected a number > 0, got {value!r}")
    return float(value)


def _site(doc: YamlDocument, meta: dict) -> Site:
    site = meta.get("site")
    if site is None:
        return Site()
    if not isinstance(site, dict):
        raise doc.error(("site",), f"expected a mapping (gravity, latitude_deg, shaft_azimuth_deg, earth_rate, "
                                   f"shaft), got {site!r}")
    gravity = _number(doc, site, ("site", "gravity"), positive=True, required=False, default=9.81)
    if not GRAVITY_RANGE[0] <= gravity <= GRAVITY_RANGE[1]:
        raise doc.error(("site", "gravity"), f"expected the local gravity in m/s^2 ({GRAVITY_RANGE[0]:g} to "
                                             f"{GRAVITY_RANGE[1]:g}), got {gravity!r}")
    latitude = _number(doc, site, ("site", "latitude_deg"), required=False)
    if latitude is not None and not -90.0 <= latitude <= 90.0:
        raise doc.error(("site", "latitude_deg"), f"expected a latitude in [-90, 90] deg, got {latitude!r}")
    azimuth = _number(doc, site, ("site", "shaft_azimuth_deg"), required=False)
    earth_rate = site.get("earth_rate", False)
    if earth_rate is None:
        earth_rate = False
    if not isinstance(earth_rate, bool):
        raise doc.error(("site", "earth_rate"), f"expected true or false, got {earth_rate!r}")
    if earth_rate:
        # The Earth rate in the stand frame needs both angles; guessing one would bias the gyro solution.
        for key, value in (("latitude_deg", latitude), ("shaft_azimuth_deg", azimuth)):
            if value is None:
                raise doc.error(("site",), f"earth_rate is true but {key!r} is missing; expected it (deg) "
                                           "to model the Earth rate")
    shaft = site.get("shaft")
    if shaft is None:
        shaft = "horizontal"
    if shaft not in SHAFT_DIRECTIONS:
        raise doc.error(("site", "shaft"), f"expected 'horizontal' or 'vertical', got {shaft!r}")
    return Site(gravity=gravity, latitude_deg=latitude, shaft_azimuth_deg=azimuth, earth_rate=earth_rate,
                shaft=shaft)


def _segments(doc: YamlDocument, raw: Any) -> list[Segment]:
    if raw is None:
        raw = []
    if not isinstance(raw, list):
        raise doc.error(("segments",), f"expected a list of segments, got {raw!r}")
    segments = []
    for i, item in enumerate(raw):
        path = ("segments", i)
        if not isinstance(item, dict):
            raise doc.error(path, f"expected a mapping {{kind, start, end[, mounting, rate, angle, axis]}}, "
                                  f"got {item!r}")
        if "kind" not in item:
            raise doc.error(path, "missing required key 'kind'")
        kind = item["kind"]
        if kind not in SEGMENT_KINDS:
            raise doc.error(path + ("kind",), f"unknown kind {kind!r}; expected stop, spin, pose or rotation")
        for key in (("mounting",) if kind in MOUNTED_KINDS else ()) + ("start", "end"):
            if key not in item:
                raise doc.error(path, f"missing required key {key!r}")
        mounting = item.get("mounting")
        if mounting is not None and (not isinstance(mounting, int) or isinstance(mounting, bool)):
            raise doc.error(path + ("mounting",), f"expected an integer mounting number, got {mounting!r}")
        if mounting is None and kind in MOUNTED_KINDS:
            raise doc.error(path + ("mounting",), f"a {kind} needs its integer mounting number, got null")
        start = _number(doc, item, path + ("start",))
        end = _number(doc, item, path + ("end",))
        if not end > start:
            raise doc.error(path + ("end",), f"end = {end!r} s is not after start = {start!r} s; "
                                             "expected end > start")
        rate = None
        if kind == "spin":
            if item.get("rate") is None:
                raise doc.error(path, "a spin needs 'rate' (the commanded table rate, rad/s)")
            rate = _number(doc, item, path + ("rate",))
        elif item.get("rate") is not None:
            rate = _number(doc, item, path + ("rate",))
        if rate is not None and not abs(rate) <= MAX_TABLE_RATE_RAD_S:
            raise doc.error(path + ("rate",), f"expected a table rate in rad/s (|rate| <= {MAX_TABLE_RATE_RAD_S:g}), "
                                              f"got {rate!r}")
        angle = axis = None
        if kind == "rotation":  # angle and axis belong to rotations; on other kinds they are extra keys
            angle = _number(doc, item, path + ("angle",), required=False)
            if item.get("axis") is not None:
                try:
                    axis = axis_vector(item["axis"])
                except ValueError as exc:
                    raise doc.error(path + ("axis",), str(exc)) from None
        segments.append(Segment(mounting=mounting, kind=kind, start=start, end=end, rate=rate, angle=angle,
                                axis=axis))
    order = sorted(range(len(segments)), key=lambda k: segments[k].start)
    for prev, cur in zip(order, order[1:]):
        if segments[cur].start < segments[prev].end:
            raise doc.error(("segments", cur, "start"),
                            f"segment starting at {segments[cur].start!r} s overlaps segments[{prev}] "
                            f"({segments[prev].start!r} to {segments[prev].end!r} s); expected disjoint segments")
    return segments


def _check_segments_in_data(doc: YamlDocument, segments: list[Segment], t: np.ndarray, imu_path: Path) -> None:
    for i, seg in enumerate(segments):
        if t.size == 0:
            raise doc.error(("segments", i), f"segment lies outside the data: {imu_path.name} has no samples")
        if seg.start < t[0]:
            raise doc.error(("segments", i, "start"),
                            f"start = {seg.start!r} s is before the first sample (t = {float(t[0])!r} s in "
                            f"{imu_path.name}); expected segments within the data")
        if seg.end > t[-1]:
            raise doc.error(("segments", i, "end"),
                            f"end = {seg.end!r} s is after the last sample (t = {float(t[-1])!r} s in "
                            f"{imu_path.name}); expected segments within the data")


def _read_csv(path: Path, required: Sequence[str]) -> tuple[list[str], np.ndarray, dict[str, np.ndarray]]:
    """Header check, then pyarrow's parser for the body (numpy's C parser without it, or when pyarrow refuses the
    body); a Python scan runs only to explain a failure."""
    with open(path, "rb") as fh:
        header_line = fh.readline().decode("utf-8", errors="replace")
    columns = [c.strip() for c in header_line.rstrip("\r\n").split(",")]
    expected = ", ".join(required)
    if columns == [""]:
        raise RecordingError(f"{path}:1: empty header; expected the columns {expected}")
    for j, name in enumerate(required):
        if j >= len(columns):
            raise RecordingError(f"{path}:1: missing column {name!r} (column {j + 1}); expected the columns "
                                 f"{expected} first, in this order")
        if columns[j] != name:
            what = "misordered column" if name in columns else "missing column"
            raise RecordingError(f"{path}:1, column {j + 1}: {what}: expected {name!r}, got {columns[j]!r} "
                                 f"(required columns: {expected}, in this order)")
    dupes = sorted({c for c in columns if columns.count(c) > 1})
    if dupes:
        raise RecordingError(f"{path}:1: duplicate column {dupes[0]!r}; expected each column once")
    ncol = len(columns)
    text_columns: dict[str, np.ndarray] = {}
    data = _read_numbers_arrow(path, ncol)
    if data is None:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "input contained no data" for a header-only file
                data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, comments=None, dtype=np.float64)
            if data.shape[0] and data.shape[1] != ncol:
                raise ValueError("column count")
        except ValueError:
            data, text_columns = _scan_csv(path, columns, len(required))
    if data.shape[0] == 0:
        data = np.empty((0, ncol))
    bad = ~np.isfinite(data[:, : len(required)])
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise RecordingError(f"{path}:{_line_of_row(path, int(row))}, column {col + 1} ({columns[col]}): expected "
                             f"a finite number, got {float(data[row, col])!r}")
    return columns, data, text_columns


def _read_numbers_arrow(path: Path, ncol: int) -> np.ndarray | None:
    """The body as (N, ncol) float64 by pyarrow's CSV reader (extra ``fast``; several threads, correctly rounded
    like numpy's parser: the same bits), or None when pyarrow is not installed or the body is anything but
    ``ncol`` plain numbers on every non-empty line. numpy's path then reads it as it always did, and locates what
    is wrong, so the errors (and the text columns) do not depend on pyarrow. Quoting is off (numpy has none) and
    no string is read as a null: a quoted or empty field fails here and goes to numpy's path."""
    try:
        import pyarrow as pa
        import pyarrow.csv as pacsv
    except ImportError:
        return None
    names = [f"c{j}" for j in range(ncol)]  # the header was checked by the caller
    try:
        table = pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(skip_rows=1, column_names=names),
            parse_options=pacsv.ParseOptions(quote_char=False, escape_char=False, ignore_empty_lines=True),
            convert_options=pacsv.ConvertOptions(column_types=dict.fromkeys(names, pa.float64()), null_values=[],
                                                 strings_can_be_null=False, quoted_strings_can_be_null=False))
    except (pa.ArrowException, ValueError, OSError):
        return None
    data = np.empty((table.num_rows, ncol))
    for j, column in enumerate(table.columns):
        row = 0
        for chunk in column.chunks:  # the float64 values buffer as it is: to_numpy() would import pandas (~1 s)
            if chunk.null_count:
                return None
            n = len(chunk)
            data[row:row + n, j] = np.frombuffer(chunk.buffers()[1], np.float64, n, 8 * chunk.offset)
            row += n
    return data


def _scan_csv(path: Path, columns: list[str], n_required: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Slow path: find the first malformed row; optional columns that are not numbers are kept as text."""
    ncol = len(columns)
    rows: list[list[str]] = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        next(fh)
        for lineno, line in enumerate(fh, start=2):
            if not line.strip():
                continue
            fields = line.rstrip("\r\n").split(",")
            if len(fields) != ncol:
                raise RecordingError(f"{path}:{lineno}: expected {ncol} comma-separated values (as in the header: "
                                     f"{', '.join(columns)}), got {len(fields)}")
            for j in range(n_required):
                try:
                    float(fields[j])
                except ValueError:
                    raise RecordingError(f"{path}:{lineno}, column {j + 1} ({columns[j]}): expected a number, "
                                         f"got {fields[j].strip()!r}") from None
            rows.append(fields)
    numeric = np.empty((len(rows), ncol))
    text_columns = {}
    for j in range(ncol):
        values = [r[j] for r in rows]
        try:
            numeric[:, j] = np.array(values, dtype=np.float64)
        except ValueError:
            numeric[:, j] = np.nan
            text_columns[columns[j]] = np.array([v.strip() for v in values])
    return numeric, text_columns


def _line_of_row(path: Path, row: int) -> int:
    """File line (1-based) of data row ``row``, allowing for blank lines (error path only)."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        next(fh)
        seen = -1
        for lineno, line in enumerate(fh, start=2):
            if line.strip():
                seen += 1
                if seen == row:
                    return lineno
    return row + 2


def _check_time(path: Path, t: np.ndarray) -> None:
    if t.size < 2:
        return
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0])
        raise RecordingError(f"{path}:{_line_of_row(path, i + 1)}, column 1 (t): t = {float(t[i + 1])!r} s is not after "
                             f"the previous sample's t = {float(t[i])!r} s; expected t strictly increasing (the IMU's "
                             "sample clock)")


# ============================================================================================== writer
def _plain(value: Any) -> Any:
    """numpy scalars/arrays and Paths -> plain Python for yaml.safe_dump and json."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Segment):
        return value.to_yaml()
    return value


def utc_now_iso() -> str:
    """Wall-clock time, ISO 8601 UTC with milliseconds (journal and ``created`` stamps)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


class _SegmentDumper(yaml.SafeDumper):
    """Segments one per line (flow style), the rest block style, as in DESIGN.md."""


def _represent_dict(dumper: yaml.SafeDumper, data: dict):
    flow = set(data) <= {"mounting", "kind", "start", "end", "rate", "angle", "axis"} and "kind" in data
    return dumper.represent_mapping("tag:yaml.org,2002:map", data.items(), flow_style=flow or None)


_SegmentDumper.add_representer(dict, _represent_dict)


def _format_rows(columns: Sequence[np.ndarray]) -> str:
    """CSV rows with repr-exact floats (shortest round-trip) and plain integers."""
    texts = [list(map(repr, np.asarray(c).tolist())) for c in columns]
    return "".join(",".join(row) + "\n" for row in zip(*texts))


class RecordingWriter:
    """Writes a run directory while the run happens, durable by construction.

    ``imu.csv`` (and ``table.csv``) and ``journal.jsonl`` are appended and flushed on every call; ``run.yaml`` is
    rewritten atomically (tmp + fsync + ``os.replace`` + fsync of the directory) whenever segments or metadata
    change. Before each rewrite the append-only files are fsynced and their sizes go into run.yaml as
    ``durable: {imu.csv: bytes, ...}``: what run.yaml says (a segment above all) is on the disk whatever
    happens next, a power cut included, and a segment whose samples are not written yet is refused. On
    resume (:meth:`reopen`) each append-only file keeps its durable part and loses only a tail that is not
    whole lines of valid rows (:mod:`benchctl.recording_repair`). ``meta`` must hold ``sample_rate_hz``;
    ``format`` is set here. The sample appends may come from another thread than the rest.
    """

    def __init__(self, run_dir: str | os.PathLike, meta: dict, extra_columns: Sequence[str] = (), *,
                 _reopen: bool = False, _lock=None):
        self.run_dir = Path(run_dir)
        if "sample_rate_hz" not in meta:
            raise ValueError("RecordingWriter: meta needs 'sample_rate_hz' (a required key of run.yaml)")
        if meta.get("format", FORMAT) != FORMAT:
            raise ValueError(f"RecordingWriter writes {FORMAT!r}, not {meta['format']!r}")
        self.extra_columns = tuple(extra_columns)
        for name in self.extra_columns:
            if name in REQUIRED_COLUMNS or "," in name:
                raise ValueError(f"extra column {name!r} clashes with the required columns or contains ','")
        meta = _plain(dict(meta))
        self.segments: list[Segment] = [Segment(**{"mounting": None, **s}) for s in meta.pop("segments", []) or []]
        meta.pop("format", None)
        meta.pop("durable", None)  # rewritten by every _write_yaml
        self.meta = {"format": FORMAT, **meta}
        self.repairs: list[dict] = []  # what reopen() cut from the append-only files (for the journal)
        self._io = threading.RLock()  # the recorder thread appends while the runner publishes segments
        self.last_t: float | None = None
        self.last_table_t: float | None = None
        self.n_samples = 0
        self.closed = False
        if not _reopen:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        self._lock_file = _lock if _lock is not None else _lock_run_dir(self.run_dir)
        if _reopen:
            self._imu = open(self.run_dir / "imu.csv", "a", encoding="utf-8")
            table_path = self.run_dir / "table.csv"
            self._table = open(table_path, "a", encoding="utf-8") if table_path.exists() else None
        else:
            if (self.run_dir / "imu.csv").exists():
                self._lock_file.close()
                raise FileExistsError(f"{self.run_dir}: already holds a recording (imu.csv); choose a new "
                                      "directory or resume it")
            self._imu = open(self.run_dir / "imu.csv", "w", encoding="utf-8")
            self._imu.write(",".join(REQUIRED_COLUMNS + self.extra_columns) + "\n")
            self._imu.flush()
            self._table = None
        self._whole = {"imu.csv": self._imu.tell()}  # bytes of whole lines in each file (what may be durable)
        if self._table is not None:
            self._whole["table.csv"] = self._table.tell()
        self._broken: dict[str, OSError] = {}  # files whose last write failed (they end in part of a line)
        self._durable: dict[str, int] = {}  # size of each file at its last fsync (run.yaml's ``durable``)
        self._dir_synced = False
        self._journal = open(self.run_dir / "journal.jsonl", "a", encoding="utf-8")
        self._whole["journal.jsonl"] = self._journal.tell()
        if not _reopen:
            fsync_dir(self.run_dir.parent)  # the run directory itself survives a power cut
        self._write_yaml()

    # ------------------------------------------------------------------ reopen (resume)
    @classmethod
    def reopen(cls, run_dir: str | os.PathLike) -> "RecordingWriter":
        """Continue writing an existing run directory (``benchctl run --resume``).

        Each append-only file (``imu.csv``, ``table.csv``, ``journal.jsonl``) keeps the part run.yaml says was
        fsynced and, after it, the whole valid lines; a line cut short by a crash or a power cut (or the
        zeros a file system can leave) and everything after it goes, and ``self.repairs`` says what. The
        metadata and segments of ``run.yaml`` are kept as they are (the runner verifies them against the data).
        """
        from benchctl.recording_repair import repair_append_only

        run_dir = Path(run_dir)
        yaml_path = run_dir / "run.yaml"
        stale = run_dir / "run.yaml.tmp"  # a rewrite cut short: run.yaml itself is the previous, whole version
        if stale.exists():
            stale.unlink()
        doc = YamlDocument.from_file(yaml_path, RecordingError, what="run.yaml")
        meta = doc.data
        if not isinstance(meta, dict):
            raise RecordingError(f"{yaml_path}: expected a mapping")
        _check_format(doc, meta)
        meta = dict(meta)
        segments = _segments(doc, meta.get("segments"))
        meta["segments"] = [s.to_yaml() for s in segments]
        durable = meta.get("durable") if isinstance(meta.get("durable"), dict) else {}
        lock = _lock_run_dir(run_dir)  # nobody else may be writing while the files are cut
        try:
            imu_path = run_dir / "imu.csv"
            if not imu_path.is_file():
                raise RecordingError(f"{imu_path}: no such file; expected the IMU samples of the run")
            repairs = [r for r in (repair_append_only(run_dir / name, durable.get(name))
                                   for name in ("imu.csv", "table.csv", "journal.jsonl")) if r]
            with open(imu_path, encoding="utf-8", errors="replace") as fh:
                columns = [c.strip() for c in fh.readline().rstrip("\r\n").split(",")]
            if tuple(columns[: len(REQUIRED_COLUMNS)]) != REQUIRED_COLUMNS:
                raise RecordingError(f"{imu_path}:1: expected the columns {', '.join(REQUIRED_COLUMNS)}")
            writer = cls(run_dir, meta, columns[len(REQUIRED_COLUMNS):], _reopen=True, _lock=lock)
        except BaseException:
            lock.close()
            raise
        writer.repairs = repairs
        writer.last_t = _last_value(run_dir / "imu.csv")
        writer.last_table_t = _last_value(run_dir / "table.csv")
        return writer

    # ------------------------------------------------------------------ samples
    def append_imu(self, t, accel, gyro, **extra) -> None:
        """Append samples: t (N,) s, accel (N,3) m/s^2, gyro (N,3) rad/s, extra columns (N,); or one sample
        (scalar t, 3-vectors). Missing extra columns are written as nan. Flushed."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        accel = np.asarray(accel, dtype=np.float64).reshape(-1, 3)
        gyro = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
        n = t.shape[0]
        if accel.shape[0] != n or gyro.shape[0] != n:
            raise ValueError(f"append_imu: {n} times but accel {accel.shape}, gyro {gyro.shape}")
        unknown = set(extra) - set(self.extra_columns)
        if unknown:
            raise ValueError(f"append_imu: unknown extra column(s) {sorted(unknown)}; declared: "
                             f"{list(self.extra_columns)}")
        if n == 0:
            return
        self._check_increasing(t, self.last_t, "imu.csv")
        if not (np.all(np.isfinite(accel)) and np.all(np.isfinite(gyro))):
            raise ValueError("append_imu: accel and gyro must be finite (the reader refuses nan/inf)")
        cols = [t, *accel.T, *gyro.T]
        for name in self.extra_columns:
            value = extra.get(name)
            if value is None:
                cols.append(np.full(n, np.nan))
            else:
                arr = np.atleast_1d(np.asarray(value))
                cols.append(np.broadcast_to(arr, (n,)) if arr.shape != (n,) else arr)
        rows = _format_rows(cols)
        with self._io:
            self._append("imu.csv", self._imu, rows)
            self.last_t = float(t[-1])
            self.n_samples += n

    def append_table(self, t, angle_rad, rate_rad_s) -> None:
        """Append turntable feedback (t s, angle rad, rate rad/s; scalars or (N,)) to table.csv. Flushed."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        angle = np.broadcast_to(np.atleast_1d(np.asarray(angle_rad, dtype=np.float64)), t.shape)
        rate = np.broadcast_to(np.atleast_1d(np.asarray(rate_rad_s, dtype=np.float64)), t.shape)
        if t.size == 0:
            return
        self._check_increasing(t, self.last_table_t, "table.csv")
        rows = _format_rows([t, angle, rate])
        with self._io:
            if self._table is None:
                path = self.run_dir / "table.csv"
                self._table = open(path, "a", encoding="utf-8")
                self._whole["table.csv"] = self._table.tell()
                if path.stat().st_size == 0:
                    self._append("table.csv", self._table, ",".join(TABLE_COLUMNS) + "\n")
            self._append("table.csv", self._table, rows)
            self.last_table_t = float(t[-1])

    def _append(self, name: str, fh, text: str) -> None:
        """Whole lines onto an append-only file, flushed (the caller holds ``self._io``). A write that fails (a
        full disk) may leave part of a line behind: the file is written no more by this writer, and the size
        run.yaml calls durable stays at its last whole line (a resume cuts the rest)."""
        if name in self._broken:
            first = self._broken[name]
            raise OSError(first.errno, f"{first.strerror} (an earlier write failed; nothing more is written to "
                                       f"it until a resume repairs it)", str(self.run_dir / name))
        try:
            fh.write(text)
            fh.flush()
        except OSError as exc:
            self._broken[name] = exc
            raise
        self._whole[name] = fh.tell()

    @staticmethod
    def _check_increasing(t: np.ndarray, last: float | None, name: str) -> None:
        if not np.all(np.isfinite(t)):
            raise ValueError(f"{name}: sample times must be finite")
        if (t.size > 1 and np.any(np.diff(t) <= 0)) or (last is not None and t[0] <= last):
            raise ValueError(f"{name}: sample times must increase strictly (last written t = {last!r} s, "
                             f"got {t[0]!r} s first)")

    # ------------------------------------------------------------------ metadata
    def add_segment(self, seg: Segment) -> None:
        """Record a completed interval and rewrite run.yaml: only once its samples are written (they are fsynced
        before run.yaml names it)."""
        _check_segment(seg, self.segments)
        if self.last_t is None or seg.end > self.last_t:
            raise ValueError(f"segment {seg} ends after the last sample written (t = {self.last_t} s); a segment is "
                             "published only once its samples are in imu.csv")
        self.segments.append(seg)
        self._write_yaml(publish=True)

    def replace_segments(self, segments: Sequence[Segment]) -> None:
        """Replace all segments at once (``benchctl segment``: the detector's) and rewrite run.yaml."""
        kept: list[Segment] = []
        for seg in segments:
            _check_segment(seg, kept)
            kept.append(seg)
        self.segments = kept
        self._write_yaml(publish=True)

    def remove_segments(self, mounting: int) -> list[Segment]:
        """Drop the segments of one mounting (an incomplete mounting before a resume); rewrites run.yaml."""
        dropped = [s for s in self.segments if s.mounting == mounting]
        self.segments = [s for s in self.segments if s.mounting != mounting]
        self._write_yaml()
        return dropped

    def update_meta(self, **keys) -> None:
        """Set top-level run.yaml keys (not ``format`` or ``segments``) and rewrite it."""
        for key in ("format", "segments"):
            if key in keys:
                raise ValueError(f"update_meta: {key!r} is managed by the writer")
        self.meta.update(_plain(keys))
        # what a resume acts on (a mounting complete, the verdict) is made durable at once; the rest may wait
        self._write_yaml(durable_rename=bool(set(keys) & {"progress", "result", "status"}))

    def journal(self, event: str, /, **fields) -> dict:
        """Append one JSON object ``{"wall": ISO-UTC, "event": event, **fields}`` to journal.jsonl; flushed
        (fsynced with the data at the next run.yaml rewrite, or by :meth:`sync`)."""
        entry = {"wall": utc_now_iso(), "event": event, **_plain(fields)}
        line = json.dumps(entry, default=str) + "\n"
        with self._io:
            self._append("journal.jsonl", self._journal, line)
        return entry

    def sync(self, names: Sequence[str] = ("imu.csv", "table.csv", "journal.jsonl")) -> dict[str, int]:
        """fsync the append-only files ``names``; returns the size of each (bytes) that is now on the disk (and
        keeps it for run.yaml's ``durable``)."""
        sizes, fds = {}, []
        with self._io:  # the flush and the size under the lock; the (slow) fsync outside it, so that the
            # recorder thread's appends never wait for the disk
            for name, fh in (("imu.csv", self._imu), ("table.csv", self._table), ("journal.jsonl", self._journal)):
                if fh is None or fh.closed or name not in names:
                    continue
                if name not in self._broken:
                    fh.flush()
                # whole lines only, measured before the fsync: a later append is not claimed durable
                sizes[name] = self._whole[name]
                fds.append(os.dup(fh.fileno()))  # the file may be closed by another thread meanwhile
        try:
            for fd in fds:
                os.fsync(fd)
        finally:
            for fd in fds:
                os.close(fd)
        self._durable.update(sizes)
        return sizes

    def _write_yaml(self, publish: bool = False, durable_rename: bool = False) -> None:
        """Rewrite run.yaml atomically (tmp, fsync, rename). ``publish``: it names new segments, so the samples
        (and the journal up to now) are fsynced first and the rename is made durable (fsync of the directory);
        ``durable_rename``: the rename only. A rewrite of other metadata claims nothing new of the data and may be
        lost in a power cut (an older run.yaml only means more is recorded again): one fsync, not five, since a
        virtual clock at 50x turns every ms of fsync into 50 ms of bench time."""
        if publish or not self._durable:
            self.sync()
        doc = dict(self.meta)
        doc["segments"] = [s.to_yaml() for s in self.segments]
        doc["durable"] = dict(self._durable)  # what run.yaml says, the data on disk already holds
        text = yaml.dump(doc, Dumper=_SegmentDumper, sort_keys=False, allow_unicode=True, width=120)
        tmp = self.run_dir / "run.yaml.tmp"
        try:
            with open(tmp, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.run_dir / "run.yaml")
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()  # the disk is full (say): run.yaml stays the previous whole version
            raise
        if publish or durable_rename or not self._dir_synced:
            fsync_dir(self.run_dir)
            self._dir_synced = True

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self.sync()
        except OSError:
            pass  # the disk is full or gone: what is on it was fsynced at the last run.yaml rewrite
        for fh in (self._imu, self._table, self._journal, self._lock_file):
            if fh is not None:
                with contextlib.suppress(OSError, ValueError):
                    fh.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _check_segment(seg: Segment, others: Sequence[Segment]) -> None:
    """What the reader would refuse in a segment, refused before it is written."""
    if seg.kind not in SEGMENT_KINDS:
        raise ValueError(f"unknown segment kind {seg.kind!r}; expected stop, spin, pose or rotation")
    if seg.kind in MOUNTED_KINDS and not isinstance(seg.mounting, int):
        raise ValueError(f"a {seg.kind} segment needs its integer mounting number, got {seg.mounting!r}")
    if seg.kind != "rotation" and (seg.angle is not None or seg.axis is not None):
        raise ValueError(f"only a rotation has an angle or axis, not a {seg.kind}")
    if seg.angle is not None and not math.isfinite(seg.angle):
        raise ValueError(f"a rotation's angle must be finite (rad), got {seg.angle!r}")
    if seg.kind == "spin" and seg.rate is None:
        raise ValueError("a spin segment needs its commanded rate (rad/s)")
    if not seg.end > seg.start:
        raise ValueError(f"segment end {seg.end} s is not after start {seg.start} s")
    for other in others:
        if seg.start < other.end and other.start < seg.end:
            raise ValueError(f"segment {seg} overlaps {other}")


def _lock_run_dir(run_dir: Path):
    """Hold ``RUN/.lock`` exclusively while writing (the OS drops it if the process dies): two processes
    never write one run directory (say, a ``--resume`` of a run that is still going)."""
    import fcntl

    fh = open(run_dir / ".lock", "a+", encoding="utf-8")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        holder = fh.read().strip() or "?"
        fh.close()
        raise RecordingError(f"{run_dir}: is being written by another process (pid {holder}); wait for it to end "
                             "or stop it first") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh


def fsync_path(path: str | os.PathLike) -> None:
    """fsync a file written by other code (a calibration file) and its directory: it survives a power cut."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    fsync_dir(Path(path).parent)


def fsync_dir(path: Path) -> None:
    """fsync a directory: a file created or renamed in it survives a power cut."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _last_value(path: Path) -> float | None:
    """First field of the last data line of a CSV file (its last time), or None."""
    if not path.exists():
        return None
    with open(path, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        size = fh.tell()
        fh.seek(max(0, size - 65536))
        lines = fh.read().splitlines()
    if len(lines) < 2 and size <= 65536:
        return None
    try:
        return float(lines[-1].split(b",")[0])
    except (ValueError, IndexError):
        return None


def write_recording(run_dir: str | os.PathLike, meta: dict, t, accel, gyro, segments: Sequence[Segment],
                    extra: dict[str, np.ndarray] | None = None) -> Path:
    """Write a whole recording at once (``benchctl simulate``); returns the run directory."""
    extra = extra or {}
    meta = {"created": utc_now_iso(), **meta}
    with RecordingWriter(run_dir, meta, tuple(extra)) as writer:
        writer.append_imu(t, accel, gyro, **extra)
        for seg in segments:
            writer.add_segment(seg)
    return Path(run_dir)
