"""``benchctl apply CAL IN.csv OUT.csv``: calibrated samples (benchctl/apply.py). Exit 0, or 2 for bad input."""

from __future__ import annotations

import argparse



def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("calibration", metavar="CAL", help="calibration file (benchctl YAML or JSON, imucal JSON)")
    p.add_argument("input", metavar="IN.csv", help="raw samples with imu.csv's columns (t, ax, ay, az, gx, gy, gz)")
    p.add_argument("output", metavar="OUT.csv", help="calibrated samples (m/s^2, rad/s), same columns")


def run(args: argparse.Namespace) -> int:
    from benchctl.apply import apply_to_csv
    from benchctl.exporters import load_calibration

    doc = load_calibration(args.calibration)  # errors: one line and their exit code from benchctl.cli.main
    n = apply_to_csv(doc, args.input, args.output)
    g = " + G f" if doc.G is not None else ""
    print(f"wrote {args.output}: {n} samples calibrated (f = S_f f' + b_f, w = S_w w' + b_w{g}; raw units "
          f"{doc.raw_units['accelerometer']}, {doc.raw_units['gyroscope']}: {doc.raw_units_from})")
    return 0
