"""``benchctl export CAL --format imucal|kalibr|c-header|json [--out FILE]``: a calibration in another tool's
format (benchctl/exporters/). Exit 0, or 2 for bad input (a calibration that lacks what the format needs, e.g.
kalibr without the noise section)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchctl.cli.common import number
from benchctl.errors import InputError

SUFFIX = {"imucal": ".imucal.json", "kalibr": ".kalibr.yaml", "c-header": ".h", "json": ".json"}


def configure_parser(p: argparse.ArgumentParser) -> None:
    from benchctl.exporters import FORMATS

    p.add_argument("calibration", metavar="CAL", help="calibration file (benchctl YAML or JSON, imucal JSON)")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--out", metavar="FILE", help="file to write (default: beside CAL, e.g. calibration.imucal.json; "
                   "- for standard output)")
    p.add_argument("--gyr-unit", choices=("deg/s", "rad/s"), help="imucal: its gyro unit (default deg/s, imucal's)")
    p.add_argument("--rate", type=number("--rate", low=0, low_open=True, high=100_000, unit="Hz"), metavar="HZ",
                   help="kalibr: update_rate (default: the run's sample rate)")
    p.add_argument("--topic", help="kalibr: rostopic (default /imu0)")
    p.add_argument("--prefix", help="c-header: prefix of the names (default BENCHCTL_IMU)")
    p.add_argument("--ctype", choices=("float", "double"), help="c-header: type of the constants (default float)")


def run(args: argparse.Namespace) -> int:
    from benchctl.exporters import export, load_calibration

    doc = load_calibration(args.calibration)  # errors: one line and their exit code from benchctl.cli.main
    text, notes = export(doc, args.format, gyr_unit=args.gyr_unit, rate_hz=args.rate, topic=args.topic,
                         prefix=args.prefix, ctype=args.ctype)
    if args.out == "-":
        sys.stdout.write(text)
        for note in notes:
            print(f"note: {note}", file=sys.stderr)
        return 0
    cal_path = Path(args.calibration)
    out = Path(args.out) if args.out else cal_path.with_name(cal_path.stem + SUFFIX[args.format])
    if out.resolve() == cal_path.resolve():
        raise InputError(f"{out}: is the calibration itself; choose another --out")
    out.write_text(text, encoding="utf-8")
    print(f"wrote {out} ({args.format})")
    for note in notes:
        print(f"  note: {note}")
    return 0
