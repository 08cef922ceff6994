"""Other tools' IMU data into ``benchctl-recording/1`` run directories: one module per source.

- :mod:`.imucal`: imucal's Ferraris session CSV and its section list (mad-lab-fau/imucal).
- :mod:`.imu_tk`: imu_tk's pair of ASCII ``.mat`` files (raw counts).
- :mod:`.generic_csv`: any logger's CSV, its columns and units stated by the user.
- :mod:`.rosbag`: ``sensor_msgs/Imu`` from a ROS 1 or ROS 2 bag (the ``rosbags`` library, extra ``rosbag``).

Each importer returns an :class:`ImportedData` (samples, their units, the segments the source gives or None);
:func:`write_run` converts nothing further, finds the segments with the static-interval detector when the
source has none, and writes the run directory with the units and the conversions stated in ``run.yaml``.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchctl.errors import InputError
from benchctl.recording import RecordingWriter, Segment, utc_now_iso
from benchctl.segmentation import Detection, SegmentationError, detect_segments


@dataclass
class ImportedData:
    """Samples read from a source, in the units ``units`` names (SI, or raw counts where the source has them).

    t: (N,) s; accel, gyro: (N,3). segments: from the source, or None (the detector finds them).
    conversions: what was converted, per quantity, in words (``"deg/s -> rad/s (x pi/180)"``).
    """

    source: str
    files: list[Path]
    t: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    sample_rate_hz: float
    units: dict[str, str]
    conversions: dict[str, str] = field(default_factory=dict)
    segments: list[Segment] | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    imu: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)  # source-specific provenance (section names, topic, ...)
    notes: list[str] = field(default_factory=list)  # said on the console
    detection: Detection | None = None  # how the detector found (some of) the segments, when it did
    source_segments: bool = False  # the source gave segments (the detector may have added to them)


@dataclass
class DetectOptions:
    """The static-interval detector's settings (benchctl/segmentation.py) for sources without segments."""

    rest_s: float | None = None
    window_s: float | None = None
    threshold: float | None = None
    min_pose_s: float | None = None
    sweep: bool = False

    def run(self, data: ImportedData, gravity: float) -> Detection:
        kwargs = {k: v for k, v in (("rest_s", self.rest_s), ("window_s", self.window_s),
                                    ("threshold", self.threshold), ("min_pose_s", self.min_pose_s))
                  if v is not None}
        try:
            return detect_segments(data.t, data.accel, data.gyro, sweep=self.sweep, gravity=gravity, **kwargs)
        except SegmentationError as exc:
            raise InputError(f"{data.files[0]}: finding the static poses: {exc}") from None


def sha256_of(path: Path) -> str:
    """A file's sha256; for a directory (a ROS 2 bag), over its files' relative paths and contents in order."""
    digest = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for file in files:
        if path.is_dir():
            digest.update(str(file.relative_to(path)).encode() + b"\0")
        with open(file, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def write_run(data: ImportedData, out: str | os.PathLike, *, gravity: float = 9.81,
              detect: DetectOptions | None = None) -> Path:
    """Write ``data`` as a run directory at ``out`` (which must not hold a recording yet)."""
    out = Path(out)
    if (out / "imu.csv").exists():
        raise InputError(f"{out}: already holds a recording (imu.csv); choose a new --out directory")
    if not gravity > 0:
        raise InputError(f"--gravity: expected the site's gravity in m/s^2 (> 0), got {gravity!r}")
    if data.t.size == 0:
        raise InputError(f"{data.files[0]}: no samples")
    if data.segments is None:
        data.detection = (detect or DetectOptions()).run(data, gravity)
        data.segments = data.detection.segments
    meta = {
        "created": utc_now_iso(),
        "sample_rate_hz": float(data.sample_rate_hz),
        "imu": dict(data.imu),
        "site": {"gravity": float(gravity)},
        "units": {"time": "s", **data.units},
        "import": {"source": data.source,
                   "files": [{"path": str(p), "sha256": sha256_of(p)} for p in data.files],
                   "converted": dict(data.conversions) or "nothing (already in the units above)",
                   **data.details},
    }
    if data.detection is not None:
        meta["segmentation"] = data.detection.meta()
    try:
        with RecordingWriter(out, meta, tuple(data.extra)) as writer:
            writer.append_imu(data.t, data.accel, data.gyro, **data.extra)
            writer.replace_segments(data.segments)
    except FileExistsError as exc:
        raise InputError(str(exc)) from None
    except ValueError as exc:  # samples the reader would refuse (not finite, time not increasing)
        raise InputError(f"{data.files[0]}: {exc}") from None
    return out


def describe(data: ImportedData, out: Path) -> str:
    """What an import did, for the console: samples, units and conversions, segments."""
    segs, detection = data.segments or [], data.detection
    n_pose = sum(s.kind == "pose" for s in segs)
    n_rot = sum(s.kind == "rotation" for s in segs)
    n_known = sum(s.kind == "rotation" and s.angle is not None for s in segs)
    lines = [f"wrote {out}: {data.t.size} samples at {data.sample_rate_hz:g} Hz over {data.t[-1] - data.t[0]:.1f} s "
             f"from {data.source} ({', '.join(str(p) for p in data.files)})",
             "units: " + ", ".join(f"{k} {v}" for k, v in data.units.items()) + " (imu.csv)"]
    for key, text in data.conversions.items():
        lines.append(f"  converted {key}: {text}")
    lines += [f"  note: {n}" for n in data.notes]
    where = "from the source" if detection is None else (
        f"{'from the source and ' if data.source_segments else ''}found by the static detector (threshold "
        f"{detection.threshold:g} x the rest's noise, rest {detection.rest.start:.2f}-{detection.rest.end:.2f} s)")
    lines.append(f"segments: {n_pose} poses, {n_rot} rotations ({n_known} with a known angle), {where}")
    return "\n".join(lines)
