"""``benchctl segment RUN``: the poses and rotations of a recording that has no segments, found by the
static-interval detector (benchctl/segmentation.py) and written into RUN/run.yaml.

Exit 0; 2 for bad input, a run that already has segments (without --replace) or data the detector cannot
segment (no initial rest).
"""

from __future__ import annotations

import argparse

import numpy as np

from benchctl.cli.common import add_detector_options
from benchctl.errors import InputError


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="run directory (benchctl-recording/1)")
    p.add_argument("--replace", action="store_true", help="replace the segments the run already has")
    p.add_argument("--dry-run", action="store_true", help="show what the detector finds; write nothing")
    add_detector_options(p)


def describe_segments(recording, segments, rest_gyro_mean) -> str:
    """One line per segment: poses with their mean |f'|, rotations with the raw gyro integrated across them."""
    units = recording.meta.get("units") or {}
    acc_unit, gyro_unit = units.get("accelerometer", "m/s^2"), units.get("gyroscope", "rad/s")
    lines = [f"  {'#':>3} {'kind':8} {'start s':>9} {'end s':>9} {'length s':>8}  what"]
    for i, seg in enumerate(segments):
        sl = recording.segment_samples(seg)
        if seg.kind == "pose":
            what = f"mean |f'| {np.linalg.norm(recording.accel[sl].mean(0)):.6g} {acc_unit}"
        else:
            w, t = recording.gyro[sl] - rest_gyro_mean, recording.t[sl]
            turned = np.linalg.norm((0.5 * (w[1:] + w[:-1]) * np.diff(t)[:, None]).sum(axis=0))  # trapezoid rule
            what = (f"raw gyro turns {np.degrees(turned):.1f} deg" if gyro_unit == "rad/s"
                    else f"raw gyro integrates to {turned:.4g} {gyro_unit} s")
            if seg.angle is not None:
                what += f" (angle given: {np.degrees(seg.angle):.1f} deg)"
        lines.append(f"  {i:>3} {seg.kind:8} {seg.start:>9.3f} {seg.end:>9.3f} {seg.end - seg.start:>8.2f}  {what}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from benchctl.cli.common import detector_options
    from benchctl.recording import RecordingWriter, read_recording

    # errors: one line and their exit code from benchctl.cli.main
    recording = read_recording(args.run, segments_required=False)
    if recording.segments and not (args.replace or args.dry_run):
        raise InputError(f"{args.run} already has {len(recording.segments)} segments; --replace to replace them "
                         "with the detector's, --dry-run to see what it finds")
    from benchctl.importers import ImportedData

    data = ImportedData(source="run", files=[recording.path / "imu.csv"], t=recording.t, accel=recording.accel,
                        gyro=recording.gyro, sample_rate_hz=recording.sample_rate_hz, units={})
    detection = detector_options(args).run(data, recording.site.gravity)
    rest = detection.rest
    print(f"initial rest {rest.start:.2f}-{rest.end:.2f} s ({'given' if rest.given else 'found'}): noise "
          f"accelerometer {_vec(rest.accel_std)}, gyro {_vec(rest.gyro_std)} (1 sigma, raw units)")
    how = "chosen by the sweep" if detection.swept else "--threshold" if args.threshold else "default"
    print(f"threshold {detection.threshold:g} x the rest's noise power ({how}), window {detection.window_s:g} s, "
          f"poses of at least {detection.min_pose_s:g} s")
    print(f"found {len(detection.poses)} poses and {len(detection.rotations)} rotations:")
    print(describe_segments(recording, detection.segments, rest.gyro_mean))
    if args.dry_run:
        print("dry run: nothing written")
        return 0
    with RecordingWriter.reopen(recording.path) as writer:
        writer.replace_segments(detection.segments)
        writer.update_meta(segmentation=detection.meta())
    print(f"wrote {len(detection.segments)} segments into {recording.path / 'run.yaml'}")
    return 0


def _vec(v) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in v) + "]"
