"""The ``benchctl-calibration/1`` document as JSON: the same mapping as the YAML file, floats written with their
shortest round-trip repr, so that it reads back (``load_calibration``, ``benchctl apply``) with every value
unchanged."""

from __future__ import annotations

import json

from benchctl.exporters import CalibrationDoc


def to_json(doc: CalibrationDoc) -> str:
    document = doc.document if doc.document is not None else doc.cal.to_dict()
    return json.dumps(document, indent=2, default=str) + "\n"
