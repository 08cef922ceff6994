"""A benchctl calibration out to other tools' formats, one module per format:

- :mod:`.json_doc`: the ``benchctl-calibration/1`` document as JSON (reads back unchanged);
- :mod:`.imucal_json`: imucal's Ferraris calibration JSON, its conventions converted (reads back too);
- :mod:`.kalibr`: kalibr's IMU YAML (noise densities and random walks from the calibration's ``noise``);
- :mod:`.c_header`: a C header a firmware includes (the model in comments, an inline function that applies it).

:func:`load_calibration` reads a calibration in any of the formats that keep the model (benchctl YAML or JSON,
imucal JSON), with the raw units it maps from (the run's ``units`` in run.yaml; SI when the run is not at hand).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from benchctl.calib.model import Calibration, CalibrationFileError
from benchctl.errors import InputError

FORMATS = ("imucal", "kalibr", "c-header", "json")
SI_RAW = {"accelerometer": "m/s^2", "gyroscope": "rad/s"}


@dataclass
class CalibrationDoc:
    """A calibration with what the exporters need beside it.

    raw_units: what the calibration maps from ({accelerometer: m/s^2 | counts, gyroscope: rad/s | counts});
    raw_units_from: where that was read (the run's run.yaml, or "assumed SI"); sample_rate_hz: the run's, when
    known; document: the file's own mapping (benchctl formats), kept for an unchanged JSON copy.
    """

    cal: Calibration
    path: Path
    raw_units: dict = field(default_factory=lambda: dict(SI_RAW))
    raw_units_from: str = "assumed SI (the run is not at hand)"
    sample_rate_hz: float | None = None
    document: dict | None = None

    @property
    def G(self) -> np.ndarray | None:
        """The gyro's g-sensitivity, (rad/s)/(m/s^2), when the calibration has it."""
        return self.cal.G

    @property
    def noise(self) -> dict | None:
        return self.cal.noise

    def apply(self, accel_raw: np.ndarray, gyro_raw: np.ndarray, temperature_c=None):
        """Calibrated f (m/s^2) and w (rad/s): f = S_f f' + b_f, w = S_w w' + b_w + G f (DESIGN.md section 8)."""
        return self.cal.apply(accel_raw, gyro_raw, temperature_c=temperature_c)


def load_calibration(path: str | Path) -> CalibrationDoc:
    """A calibration file: benchctl's YAML (``benchctl-calibration/1``), its JSON export, or imucal's JSON."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file; expected a calibration (benchctl-calibration/1 YAML or JSON, or "
                         "imucal's JSON)")
    text = path.read_text(encoding="utf-8", errors="replace")
    try:
        if path.suffix.lower() == ".json":
            try:
                document = json.loads(text)
            except json.JSONDecodeError as exc:
                raise InputError(f"{path}:{exc.lineno}:{exc.colno}: not valid JSON: {exc.msg}") from None
            if isinstance(document, dict) and "cal_type" in document:
                from benchctl.exporters.imucal_json import from_imucal

                return from_imucal(document, path)
        else:
            try:
                document = yaml.safe_load(text)
            except yaml.YAMLError as exc:
                raise InputError(f"{path}: not valid YAML: {exc}") from None
        cal = Calibration.from_dict(document, str(path))
    except CalibrationFileError as exc:
        raise InputError(str(exc)) from None
    doc = CalibrationDoc(cal=cal, path=path, document=document)
    _units_from_run(doc)
    return doc


def _units_from_run(doc: CalibrationDoc) -> None:
    """The raw units and sample rate of the run the calibration came from (its run.yaml), when it is at hand."""
    run = (doc.cal.source or {}).get("run")
    # the run as named at solve time, else the calibration's own directory (RUN/calibration.yaml)
    candidates = ([Path(run) / "run.yaml"] if run else []) + [doc.path.parent / "run.yaml"]
    run_yaml = next((c for c in candidates if c.is_file()), None)
    if run_yaml is None:
        return
    try:
        meta = yaml.safe_load(run_yaml.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError):
        return
    if not isinstance(meta, dict):
        return
    units = meta.get("units") if isinstance(meta.get("units"), dict) else {}
    doc.raw_units = {k: units.get(k, SI_RAW[k]) for k in SI_RAW}
    doc.raw_units_from = f"{run_yaml}"
    rate = meta.get("sample_rate_hz")
    if isinstance(rate, (int, float)) and rate > 0:
        doc.sample_rate_hz = float(rate)


def export(doc: CalibrationDoc, fmt: str, **options) -> tuple[str, list[str]]:
    """The text of ``doc`` in ``fmt`` and notes for the console."""
    if fmt == "json":
        from benchctl.exporters.json_doc import to_json

        return to_json(doc), []
    if fmt == "imucal":
        from benchctl.exporters.imucal_json import to_imucal_text

        return to_imucal_text(doc, gyr_unit=options.get("gyr_unit") or "deg/s")
    if fmt == "kalibr":
        from benchctl.exporters.kalibr import to_kalibr

        return to_kalibr(doc, rate_hz=options.get("rate_hz"), topic=options.get("topic") or "/imu0")
    if fmt == "c-header":
        from benchctl.exporters.c_header import to_c_header

        return to_c_header(doc, prefix=options.get("prefix") or "BENCHCTL_IMU", ctype=options.get("ctype") or "float")
    raise InputError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
