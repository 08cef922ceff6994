"""Results out: export to imucal, kalibr, a C header and JSON, and apply; round trips where the format allows."""

from __future__ import annotations

import json
import math
import shutil
import subprocess

import numpy as np
import pytest
import yaml

from benchctl.cli import main
from benchctl.exporters import export, load_calibration
from benchctl.recording import write_recording


def _calibration_file(run_dir, *, g_sensitivity=True, noise=True, units=None, seed=0):
    """A calibration with every part the exporters read, in RUN/calibration.yaml beside a run.yaml that says the
    raw units and the sample rate."""
    rng = np.random.default_rng(seed)
    S_f = np.eye(3) + 0.02 * rng.standard_normal((3, 3))
    S_w = np.eye(3) + 0.02 * rng.standard_normal((3, 3))
    if units and units.get("accelerometer") == "counts":
        S_f, S_w = S_f * 9.81 / 3730, S_w / 6258
    doc = {
        "format": "benchctl-calibration/1", "model": "f = S_f f' + b_f; w = S_w w' + b_w + G f", "gauge": "symmetric",
        "method": "mle", "imu": {"serial": "SIM-0042"},
        "accelerometer": {"matrix": S_f.tolist(), "bias": (0.1 * rng.standard_normal(3)).tolist(),
                          "matrix_std": np.full((3, 3), 1e-5).tolist(), "bias_std": [1e-4] * 3},
        "gyroscope": {"matrix": S_w.tolist(), "bias": (0.01 * rng.standard_normal(3)).tolist(),
                      "matrix_std": np.full((3, 3), 2e-5).tolist(), "bias_std": [1e-5] * 3},
        "residuals": {"accel_rms": 0.001}, "source": {"run": str(run_dir), "created": "2026-12-17T06:00:00Z"},
    }
    if g_sensitivity:
        doc["gyroscope"]["g_sensitivity"] = (1e-4 * rng.standard_normal((3, 3))).tolist()
        doc["gyroscope"]["g_sensitivity_std"] = np.full((3, 3), 1e-6).tolist()
    if noise:
        doc["noise"] = {"accelerometer": {"white_density": [1.1e-3, 1.3e-3, 1.2e-3], "bias_instability": [1e-4] * 3,
                                          "random_walk": [2e-5, 3e-5, 1e-5]},
                        "gyroscope": {"white_density": [1e-4, 1.5e-4, 1.2e-4], "bias_instability": [1e-5] * 3,
                                      "random_walk": [2e-6, 1e-6, 3e-6]}}
    t = np.arange(10) / 200.0
    meta = {"sample_rate_hz": 200.0}
    if units:
        meta["units"] = units
    write_recording(run_dir, meta, t, np.zeros((10, 3)), np.zeros((10, 3)), [])
    path = run_dir / "calibration.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path, doc


def _raw(n=50, seed=1):
    rng = np.random.default_rng(seed)
    return rng.normal(0, 9.81, (n, 3)), rng.normal(0, 2.0, (n, 3))


def _cli(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return code, out, err


def test_apply_uses_g_sensitivity(tmp_path):
    path, d = _calibration_file(tmp_path / "run")
    doc = load_calibration(path)
    a, w = _raw()
    f, omega = doc.apply(a, w)
    S_f, b_f = np.array(d["accelerometer"]["matrix"]), np.array(d["accelerometer"]["bias"])
    S_w, b_w, G = (np.array(d["gyroscope"]["matrix"]), np.array(d["gyroscope"]["bias"]),
                   np.array(d["gyroscope"]["g_sensitivity"]))
    assert np.allclose(f, a @ S_f.T + b_f, rtol=1e-14, atol=1e-14)
    assert np.allclose(omega, w @ S_w.T + b_w + f @ G.T, rtol=1e-14, atol=1e-14)
    assert doc.raw_units == {"accelerometer": "m/s^2", "gyroscope": "rad/s"} and doc.sample_rate_hz == 200.0


def test_json_round_trip_values_unchanged(tmp_path, capsys):
    path, d = _calibration_file(tmp_path / "run")
    code, out, err = _cli(capsys, "export", str(path), "--format", "json")
    assert code == 0, err
    exported = tmp_path / "run" / "calibration.json"
    back = load_calibration(exported)
    assert json.loads(exported.read_text()) == d  # the whole document, every float bit for bit
    orig = load_calibration(path)
    for name in ("S_f", "b_f", "S_w", "b_w", "S_f_std", "b_f_std", "S_w_std", "b_w_std"):
        assert np.array_equal(getattr(back.cal, name), getattr(orig.cal, name)), name
    assert np.array_equal(back.G, orig.G) and back.noise == orig.noise


@pytest.mark.parametrize("units, gyr_unit", [(None, "deg/s"), (None, "rad/s"),
                                             ({"accelerometer": "counts", "gyroscope": "counts"}, "deg/s")])
def test_imucal_export_is_what_imucal_itself_applies_and_reads_back(tmp_path, units, gyr_unit):
    imucal = pytest.importorskip("imucal")
    path, _ = _calibration_file(tmp_path / "run", units=units)
    doc = load_calibration(path)
    text, notes = export(doc, "imucal", gyr_unit=gyr_unit)
    out = tmp_path / "cal.imucal.json"
    out.write_text(text)
    info = imucal.CalibrationInfo.from_json_file(out)  # imucal's own reader and model
    assert type(info).__name__ == "FerrarisCalibrationInfo"
    a, w = _raw()
    counts = units is not None
    if counts:
        a, w = 32768 + 380 * a, 32768 + 6258 * w
    per = math.pi / 180 if gyr_unit == "deg/s" else 1.0
    w_in = w if counts else w / per  # imucal is given the gyro in its from_gyr_unit
    f_imucal, w_imucal = info.calibrate(a, w_in, info.from_acc_unit, info.from_gyr_unit)
    f, omega = doc.apply(a, w)
    assert np.allclose(f_imucal, f, rtol=1e-11, atol=1e-11)
    assert np.allclose(w_imucal * per, omega, rtol=1e-11, atol=1e-13)
    assert info.from_gyr_unit == ("counts" if counts else gyr_unit) and info.gyr_unit == gyr_unit
    assert any("uncertainties" in n for n in notes)
    # and back: imucal's JSON read as a calibration gives the same model
    back = load_calibration(out)
    for name in ("S_f", "b_f", "S_w", "b_w"):
        assert np.allclose(getattr(back.cal, name), getattr(doc.cal, name), rtol=1e-12, atol=1e-15), name
    assert np.allclose(back.G, doc.G, rtol=1e-10, atol=1e-16)
    assert back.raw_units == doc.raw_units


def test_kalibr_export_takes_the_noise_and_refuses_without_it(tmp_path, capsys):
    path, d = _calibration_file(tmp_path / "run")
    code, out, err = _cli(capsys, "export", str(path), "--format", "kalibr", "--topic", "/imu/data")
    assert code == 0, err
    k = yaml.safe_load((tmp_path / "run" / "calibration.kalibr.yaml").read_text())
    assert k == {"accelerometer_noise_density": 1.3e-3, "accelerometer_random_walk": 3e-5,
                 "gyroscope_noise_density": 1.5e-4, "gyroscope_random_walk": 3e-6, "rostopic": "/imu/data",
                 "update_rate": 200.0}
    bare, _ = _calibration_file(tmp_path / "bare", noise=False)
    code, out, err = _cli(capsys, "export", str(bare), "--format", "kalibr")
    assert code == 2 and "no noise section: kalibr's IMU YAML needs the noise densities" in err
    assert "nothing written" in err and not (tmp_path / "bare" / "calibration.kalibr.yaml").exists()


@pytest.mark.parametrize("ctype, rtol", [("double", 1e-13), ("float", 2e-6)])
def test_c_header_compiles_and_computes_what_benchctl_applies(tmp_path, capsys, ctype, rtol):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler (CI installs gcc: .ci/run)")
    path, _ = _calibration_file(tmp_path / "run")
    header = tmp_path / "imu_cal.h"
    code, _, err = _cli(capsys, "export", str(path), "--format", "c-header", "--ctype", ctype, "--prefix", "DUT",
                        "--out", str(header))
    assert code == 0, err
    text = header.read_text()
    assert "f = S_f f' + b_f" in text and "w = S_w w' + b_w + G f" in text and '#define DUT_SERIAL "SIM-0042"' in text
    main_c = tmp_path / "main.c"
    main_c.write_text(f"""#include <stdio.h>
#include "imu_cal.h"
int main(void) {{
    {ctype} a[3], w[3], f[3], g[3];
    double in[6];
    while (scanf("%lf %lf %lf %lf %lf %lf", &in[0], &in[1], &in[2], &in[3], &in[4], &in[5]) == 6) {{
        for (int i = 0; i < 3; ++i) {{ a[i] = ({ctype})in[i]; w[i] = ({ctype})in[3 + i]; }}
        dut_calibrate(a, w, f, g);
        printf("%.17g %.17g %.17g %.17g %.17g %.17g\\n", (double)f[0], (double)f[1], (double)f[2],
               (double)g[0], (double)g[1], (double)g[2]);
    }}
    return 0;
}}
""")
    exe = tmp_path / "apply"
    subprocess.run([cc, "-std=c99", "-Wall", "-Werror", "-Wno-unused-variable", "-Wno-unused-const-variable",
                    "-o", str(exe), str(main_c)], check=True, cwd=tmp_path)
    a, w = _raw()
    result = subprocess.run([str(exe)], input="\n".join(" ".join(repr(x) for x in row) for row in np.hstack([a, w]).tolist()),
                            capture_output=True, text=True, check=True)
    got = np.loadtxt(result.stdout.splitlines())
    f, omega = load_calibration(path).apply(a, w)
    assert np.allclose(got[:, :3], f, rtol=rtol, atol=rtol * 10) and np.allclose(got[:, 3:], omega, rtol=rtol,
                                                                                atol=rtol)


def test_apply_command_calibrates_a_csv_and_keeps_the_other_columns(tmp_path, capsys):
    path, _ = _calibration_file(tmp_path / "run")
    a, w = _raw(20)
    raw = tmp_path / "raw.csv"
    temp = 20 + np.arange(20) / 10
    raw.write_text("t,ax,ay,az,gx,gy,gz,temp\n" + "".join(
        ",".join(repr(float(x)) for x in (i / 100, *a[i], *w[i], temp[i])) + "\n" for i in range(20)))
    code, out, err = _cli(capsys, "apply", str(path), str(raw), str(tmp_path / "cal.csv"))
    assert code == 0, err and "+ G f" in out
    got = np.loadtxt(tmp_path / "cal.csv", delimiter=",", skiprows=1)
    f, omega = load_calibration(path).apply(a, w)
    assert np.array_equal(got[:, 1:4], f) and np.array_equal(got[:, 4:7], omega)
    assert np.array_equal(got[:, 0], np.arange(20) / 100) and np.array_equal(got[:, 7], temp)
    # an imucal JSON applies the same
    code, _, err = _cli(capsys, "export", str(path), "--format", "imucal")
    assert code == 0, err
    code, _, err = _cli(capsys, "apply", str(tmp_path / "run" / "calibration.imucal.json"), str(raw),
                        str(tmp_path / "cal2.csv"))
    assert code == 0, err
    assert np.allclose(np.loadtxt(tmp_path / "cal2.csv", delimiter=",", skiprows=1), got, rtol=1e-12, atol=1e-14)


def test_bad_input_is_refused_by_name(tmp_path, capsys):
    code, _, err = _cli(capsys, "export", str(tmp_path / "none.yaml"), "--format", "json")
    assert code == 2 and "none.yaml: no such file; expected a calibration" in err
    broken = tmp_path / "cal.yaml"
    broken.write_text("format: benchctl-calibration/1\naccelerometer: {matrix: [[1, 0], [0, 1]]}\n")
    code, _, err = _cli(capsys, "export", str(broken), "--format", "c-header")
    assert code == 2 and "accelerometer.matrix: expected finite numbers of shape (3, 3)" in err
    path, _ = _calibration_file(tmp_path / "run")
    raw = tmp_path / "raw.csv"
    raw.write_text("t,ax,ay,az,gx,gy\n0,1,2,3,4,5\n")
    code, _, err = _cli(capsys, "apply", str(path), str(raw), str(tmp_path / "out.csv"))
    assert code == 2 and "raw.csv:1: missing column 'gz'; expected imu.csv's columns t, ax, ay, az, gx, gy, gz" in err
    code, _, err = _cli(capsys, "export", str(path), "--format", "c-header", "--prefix", "9bad")
    assert code == 2 and "--prefix: expected a C identifier" in err
