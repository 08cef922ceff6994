"""Drivers from outside (issue 13 item 5): entry points benchctl.imu_drivers / benchctl.table_drivers. The example
plugin tests/plugins/benchctl-acme is installed with pip into a directory of its own (put on the path: the test
environment, not the developer's venv, gets it) and used by name from `benchctl imu record` and a station file."""

import importlib
import os
import shutil
import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import numpy as np
import pytest

import drivers
from benchctl.cli import main
from benchctl.station import StationError, build_station, load_station
from drivers import IMU_DRIVERS, TABLE_DRIVERS, load_imu_driver, load_table_driver
from drivers.line_serial import LineSerialImu
from drivers.xsens_serial import XsensSerialImu

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "tests" / "plugins" / "benchctl-acme"


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory):
    """pip install the plugin (a copy of its source: the build writes beside it) into a fresh directory."""
    source = tmp_path_factory.mktemp("acme-src") / "benchctl-acme"
    shutil.copytree(PLUGIN, source)
    site = tmp_path_factory.mktemp("acme-site")
    done = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                           "--no-index", "--target", str(site), str(source)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return site


@pytest.fixture
def plugin(plugin_site, monkeypatch):
    monkeypatch.syspath_prepend(str(plugin_site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(plugin_site), str(ROOT)]))
    importlib.invalidate_caches()
    yield plugin_site
    sys.modules.pop("benchctl_acme", None)


def test_built_in_names_and_the_line_serial_entry_point():
    assert load_imu_driver("xsens-serial") is XsensSerialImu
    assert load_imu_driver("line-serial") is LineSerialImu  # benchctl's own entry point
    assert IMU_DRIVERS.source("line-serial").startswith("benchctl ")
    with pytest.raises(ValueError, match=r"unknown IMU driver 'mti-9'; expected one of .*line-serial, xsens-can, "
                                         r"xsens-serial \(built-in, or installed under the 'benchctl.imu_drivers'"):
        load_imu_driver("mti-9")


def test_a_plugin_cannot_replace_a_built_in(monkeypatch):
    fake = [EntryPoint("xsens-serial", "drivers.line_serial:LineSerialImu", drivers.IMU_GROUP)]
    monkeypatch.setattr(drivers, "entry_points", lambda group: fake if group == drivers.IMU_GROUP else [])
    assert load_imu_driver("xsens-serial") is XsensSerialImu and list(IMU_DRIVERS) == ["xsens-can", "xsens-serial"]


def test_the_installed_plugin_provides_an_imu_and_a_table_driver(plugin):
    imu_cls, table_cls = load_imu_driver("acme-evb"), load_table_driver("acme-geared")
    assert imu_cls.__module__ == "benchctl_acme" and issubclass(imu_cls, LineSerialImu)
    assert table_cls.__name__ == "AcmeGearedTable" and "acme-geared" in TABLE_DRIVERS
    assert IMU_DRIVERS.source("acme-evb") == "benchctl-acme 1.0.0"
    with pytest.raises(ValueError, match="expected one of acme-evb, line-serial, xsens-can, xsens-serial"):
        load_imu_driver("acme-evb2")
    table = table_cls(interface="virtual", channel="acme-test")
    assert (table.node, table.gear_ratio) == (3, 10.0)
    table.close()


def station_file(tmp_path, port, extra=""):
    path = tmp_path / "acme-station.yaml"
    path.write_text(f"""format: benchctl-station/1
id: acme-bench
imu: {{driver: acme-evb, port: {port}, serial: EVB42-0007{extra}}}
table: {{driver: odrive-can, interface: virtual, channel: acme-station}}
""")
    return path


def test_a_station_file_uses_the_plugin_by_name_and_checks_its_options(plugin, tmp_path):
    station = load_station(station_file(tmp_path, "/dev/ttyACM0"))
    assert station.imu.name == "acme-evb" and station.imu.options["serial"] == "EVB42-0007"
    built = build_station(station, {})
    try:
        assert type(built.imu).__name__ == "AcmeEvbImu" and built.imu.device_info().serial == "EVB42-0007"
    finally:
        built.close()
    with pytest.raises(StationError, match=r"imu.odr: unknown option 'odr' for driver acme-evb; expected one of "
                                           r"baudrate, min_wall_timeout_s, port, serial, timeout_s"):
        load_station(station_file(tmp_path, "/dev/ttyACM0", ", odr: 100"))


def test_benchctl_imu_record_with_the_plugin_from_a_station_file(plugin, tmp_path):
    """In a fresh interpreter (the entry point found on the path), against the plugin's board emulated on a pty
    in this process on the real clock."""
    from benchctl.clock import RealClock
    from test_xsens_serial import smooth_source

    emu = load_imu_driver("acme-evb").emulator(smooth_source, RealClock())
    port = emu.start()
    try:
        out = tmp_path / "imu.csv"
        done = subprocess.run([sys.executable, "-m", "benchctl.cli", "imu", "record", "--station",
                               str(station_file(tmp_path, port)), "--rate", "200", "--samples", "400", "--out",
                               str(out)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    finally:
        emu.close()
    assert done.returncode == 0, done.stderr
    assert "acme-evb on" in done.stdout and "EVB42-0007" in done.stdout and "ACME EVB-42" in done.stdout
    assert "recorded 400 samples" in done.stdout and "gaps:     0 (0 samples lost" in done.stdout
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert data.shape == (400, 10) and np.all(np.round(np.diff(data[:, 0]) * 1e3, 6) == 5.0)  # the board's ms
    assert "ODR 200" in emu.commands_seen and emu.rate_hz == 200


def test_benchctl_imu_record_by_driver_name_and_options(plugin, tmp_path, capsys):
    """--driver with --opt, and --port sim: the plugin's class brings its emulator (inherited)."""
    out = tmp_path / "x.csv"
    rc = main(["imu", "record", "--driver", "acme-evb", "--port", "sim", "--opt", "serial=EVB42-0001", "--rate",
               "100", "--samples", "300", "--out", str(out), "--sim-speed", "20"])
    assert rc == 0, capsys.readouterr().err
    assert "EVB42-0001" in capsys.readouterr().out
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert np.all(np.round(np.diff(data[:, 0]) * 1e3, 6) == 10.0)
    assert np.allclose(np.linalg.norm(data[:, 1:4], axis=1), 9.81, rtol=0.1)  # an IMU at rest: |f| ~ g
    rc = main(["imu", "info", "--driver", "acme-evb", "--port", "sim", "--opt", "odr=5"])
    assert rc == 2 and "unexpected keyword argument 'odr'" in capsys.readouterr().err
