"""Monte Carlo accuracy of the multi-position solver on simulated plans against its own Cramer-Rao bound, and its
scores on the peers' real data beside the peers' own.

Plans (benchctl/simulate_plans.py): ``ferraris`` (six poses, three 360 deg turns about the vertical, sectioned as
imucal does; a box square to 1 mrad), ``multipos`` (a rest, then 24 static poses reached by hand-like rotations
of 2 s about wandering axes; one fixed plan, plan seed 7), ``vertical-table`` (ten mountings on a table turning
about the vertical, 1.25-turn moves, angle feedback). MEMS truth drawn per trial, 0.01 m/s^2 and 1e-3 rad/s
white noise per sample, 100 Hz. J = RMS over trials and entries after the Procrustes gauge removal; CRLB = the
root mean square over the trials of the bound at the truth with the true noise (benchctl/calib/multipos_crlb.py);
error/sigma = RMS of (estimate - truth) / reported sigma pooled over the trials and the 24 parameters.

    python benchmarks/multipos_accuracy.py --trials 100 --jobs 1
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchctl.simulate_plans import monte_carlo_summary, monte_carlo_trial  # noqa: E402

PLANS = {
    "ferraris": {},
    "multipos": dict(n_poses=24, pose_s=2.0, move_s=2.0, rest_s=5.0, plan_seed=7),
    "vertical-table": {},
}
KEYS = [("accelerometer", "J1"), ("accelerometer", "J2"), ("accelerometer", "J3"),
        ("gyroscope", "J1"), ("gyroscope", "J2"), ("gyroscope", "J3")]


def one(args):
    """One trial, or None when the result's own residual test refused it (a false alarm on simulated data);
    with the test's worst ratios (pose channels, motion groups)."""
    from benchctl.calib.sanity import ResultRejected

    plan, seed = args
    t0 = time.perf_counter()
    try:
        trial = monte_carlo_trial(plan, seed, **PLANS[plan])
    except ResultRejected:
        return None, time.perf_counter() - t0
    check = trial.pop("calibration").extra["result_check"]
    trial.pop("truth")
    trial["check"] = (max(check["ratio"]), max(check["motion_ratio"].values(), default=float("nan")))
    return trial, time.perf_counter() - t0


def peer_scores() -> list[str]:
    """The peers' data imported and solved with the defaults, scored as the peers score themselves."""
    import tempfile

    from benchctl.calib.consistency import consistency_scores
    from benchctl.importers import write_run
    from benchctl.importers.imu_tk import read_imu_tk
    from benchctl.importers.imucal import read_imucal
    from benchctl.recording import read_recording
    from benchctl.solve import solve_recording

    peers = ROOT / "tests" / "data" / "peers"
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        rec = read_recording(write_run(read_imucal(peers / "example_ferraris_session.csv",
                                                   peers / "example_ferraris_session_list.json", 102.4),
                                       Path(tmp) / "imucal"))
        s = consistency_scores(rec, solve_recording(rec, "auto"), gravity=9.81)
        lines.append(f"| imucal example session | largest abs(abs(mean f) - g) over its {s['poses']} poses | 0.0006 m/s^2 "
                     f"| {s['pose_norm_max_m_s2']:.5f} m/s^2 |")
        lines.append(f"| imucal example session | largest abs(integrated angle - 360 deg) of its "
                     f"{len(s['rotations'])} rotations | 0.01 deg | {s['rotation_max_error_deg']:.5f} deg |")
        rec = read_recording(write_run(read_imu_tk(peers / "xsens_acc.mat", peers / "xsens_gyro.mat"),
                                       Path(tmp) / "imutk", gravity=9.81744))
        s = consistency_scores(rec, solve_recording(rec, "auto"), gravity=9.81744)
        lines.append(f"| imu_tk xsens data (raw counts) | RMS of abs(abs(mean f) - g) over its {s['poses']} poses "
                     f"(g = 9.81744) | 0.00112 m/s^2 | {s['pose_norm_rms_m_s2']:.5f} m/s^2 |")
        lines.append(f"| imu_tk xsens data (raw counts) | RMS angle, gravity carried by the gyro to the next pose vs "
                     f"measured there, {len(s['transport_angle_deg'])} moves | 0.517 deg | "
                     f"{s['transport_rms_deg']:.3f} deg |")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--plans", default=",".join(PLANS))
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--seed0", type=int, default=5000)
    p.add_argument("--no-peers", action="store_true")
    args = p.parse_args(argv)
    header = f"{'plan':<15} {'row':<12} " + " ".join(f"{a[:3] + ' ' + j:>9}" for a, j in KEYS)
    for plan in filter(None, args.plans.split(",")):
        t0 = time.perf_counter()
        with ProcessPoolExecutor(args.jobs) as pool:
            out = list(pool.map(one, [(plan, args.seed0 + i) for i in range(args.trials)]))
        trials = [t for t, _ in out if t is not None]
        refused = len(out) - len(trials)
        s = monte_carlo_summary(trials)
        worse = monte_carlo_summary(trials, error_factor=2.0)
        bound = {k: s["J"][k[0]][k[1]] / s["ratio"][k[0]][k[1]] for k in KEYS}
        print(header)
        print(f"{plan:<15} {'MC':<12} " + " ".join(f"{s['J'][a][j]:9.2e}" for a, j in KEYS))
        print(f"{plan:<15} {'CRLB':<12} " + " ".join(f"{bound[(a, j)]:9.2e}" for a, j in KEYS))
        print(f"{plan:<15} {'MC/CRLB':<12} " + " ".join(f"{s['ratio'][a][j]:9.2f}" for a, j in KEYS))
        print(f"{plan:<15} {'2x worse':<12} " + " ".join(f"{worse['ratio'][a][j]:9.2f}" for a, j in KEYS))
        times = sorted(dt for _, dt in out)
        print(f"# {plan}: {args.trials} trials, error/sigma RMS {s['z_rms']:.3f} over {s['n_z']} values (2x worse: "
              f"{worse['z_rms']:.2f}); median trial {times[len(times) // 2]:.2f} s; "
              f"{time.perf_counter() - t0:.0f} s wall on {args.jobs} process(es)")
        pose_r = sorted(t["check"][0] for t in trials)
        motion_r = sorted(t["check"][1] for t in trials)
        print(f"# {plan}: residual test refused {refused} of {len(out)} trials; worst channel ratio median "
              f"{pose_r[len(pose_r) // 2]:.3f}, max {pose_r[-1]:.3f} (bound 1.5); worst motion group median "
              f"{motion_r[len(motion_r) // 2]:.3f}, max {motion_r[-1]:.3f} (bound 5; nan: no group with redundancy)\n")
    if not args.no_peers:
        print("| data | score | the peer's own result | benchctl (import and solve, defaults) |")
        print("|---|---|---|---|")
        print("\n".join(peer_scores()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
