"""Station files: the shipped ones load; malformed ones get an exact message; a station file with real drivers
(pointed at emulated devices) runs a procedure."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import can
import pytest

from benchctl.clock import RealClock
from benchctl.procedure import load_procedure
from benchctl.recording import read_recording
from benchctl.errors import EXIT_PASS
from benchctl.operators import AutoOperator
from benchctl.runner import Runner
from benchctl.station import (StationError, build_station, load_station, merged_site, simulated_station_config)

ROOT = Path(__file__).resolve().parents[1]

REAL = """\
format: benchctl-station/1
id: bench-1
site: {gravity: 9.8155, latitude_deg: 55.7, shaft_azimuth_deg: 12.0}
imu: {driver: xsens-serial, port: /dev/ttyUSB0, baudrate: 921600}
table: {driver: odrive-can, interface: socketcan, channel: can0, node: 0, gear_ratio: 1.0}
"""


def _error(tmp_path, text):
    path = tmp_path / "station.yaml"
    path.write_text(text)
    with pytest.raises(StationError) as exc:
        load_station(path)
    return path, str(exc.value)


def test_shipped_station_files_load():
    sim = load_station(ROOT / "stations" / "sim.yaml")
    assert sim.id == "sim" and sim.simulated["speed"] == 50 and sim.simulated["seed"] == 1 and sim.imu is None
    bench = load_station(ROOT / "stations" / "bench-example.yaml")
    assert bench.imu.name == "xsens-serial" and bench.imu.options["baudrate"] == 921600
    assert bench.table.name == "odrive-can" and bench.table.options == {"interface": "socketcan", "channel": "can0",
                                                                       "node": 0, "gear_ratio": 1.0}
    assert bench.describe()["sha256"] == bench.sha256 and len(bench.sha256) == 64


def test_station_site_overrides_the_procedure_site(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text(REAL)
    cfg = load_station(path)
    site = merged_site({"gravity": 9.81, "latitude_deg": 10.0, "shaft_azimuth_deg": None, "earth_rate": True}, cfg.site)
    assert site == {"gravity": 9.8155, "latitude_deg": 55.7, "shaft_azimuth_deg": 12.0, "earth_rate": True}


@pytest.mark.parametrize("edit, line, message", [
    (lambda t: t.replace("benchctl-station/1", "benchctl-station/7"), 1,
     "format: unknown format 'benchctl-station/7'; expected 'benchctl-station/1'"),
    (lambda t: t.replace("id: bench-1\n", ""), 1, "missing required key 'id'"),
    (lambda t: t.replace("port: /dev/ttyUSB0", "prot: /dev/ttyUSB0"), 4,
     "imu: missing required option 'port' for driver xsens-serial"),
    (lambda t: t.replace("baudrate: 921600", "baudrate: 921600, parity: N"), 4,
     "imu.parity: unknown option 'parity' for driver xsens-serial; expected one of baudrate, config_attempts, "
     "idle_flush_wall_s, max_baudrate, min_wall_timeout_s, port, precision, reopen_timeout_s, switch_baudrate, "
     "time_tolerance_ticks, timeout_s"),
    (lambda t: t.replace("driver: odrive-can", "driver: odrive-usb"), 5,
     "table.driver: unknown table driver 'odrive-usb'; expected one of cia402, odrive-can"),
    (lambda t: t.replace("node: 0", "node: zero"), 5,
     "table.node: expected int like the driver's default 0, got 'zero'"),
    (lambda t: t.replace("gravity: 9.8155", "gravity: 98.155"), 3,
     "site.gravity: expected the local gravity in m/s^2 (9.7 to 9.9), got 98.155"),
    (lambda t: t.replace("latitude_deg: 55.7", "latitude: 55.7"), 3,
     "site.latitude: unknown key 'latitude'; expected one of gravity, latitude_deg, shaft_azimuth_deg, earth_rate"),
    (lambda t: t.replace("table: {", "tables: {"), 5,
     "tables: unknown key 'tables'; expected one of format, id, description, site, imu, imus, on_imu_fault, table, simulated, "
     "store, outbox, self_check"),
    (lambda t: t.replace("imu: {driver: xsens-serial, port: /dev/ttyUSB0, baudrate: 921600}\n", ""), 1,
     "missing required key 'imu' (or 'imus', or 'simulated' for the simulated station)"),
    (lambda t: t + "simulated: {speed: 50}\n", 4,
     "imu: a simulated station has no real drivers; expected either 'simulated' (with at most table limits: "
     "max_rate, max_accel, min_accel, max_segment, max_run) or 'imu' and 'table'"),
    (lambda t: t.replace("imu: {driver: xsens-serial,", "imu: {driver: xsens-serial, clock: wall,"), 4,
     "imu.clock: option 'clock' is set by the station, not the file"),
])
def test_malformed_station_file(tmp_path, edit, line, message):
    path, msg = _error(tmp_path, edit(REAL))
    assert msg == f"{path}:{line}: {message}"


@pytest.mark.parametrize("sim, message", [
    ("{speed: 0}", "simulated.speed: expected a speed-up factor from 0.1 to 1000, got 0"),
    ("{grade: consumer}", "simulated.grade: expected one of mems, tactical, got 'consumer'"),
    ("{seed: -1}", "simulated.seed: expected an integer >= 0 (below 2^32), got -1"),
    ("{sped: 50}", "simulated.sped: unknown key 'sped'; expected one of speed, seed, grade, tilt_deg, fixture_deg, "
                   "sigma_f, sigma_w, wobble_rad, device_id, imus, table"),
    ("{table: acutrol}", "simulated.table: expected one of odrive-can, cia402, got 'acutrol'"),
])
def test_malformed_simulated_station(tmp_path, sim, message):
    path, msg = _error(tmp_path, f"format: benchctl-station/1\nid: sim\nsimulated: {sim}\n")
    assert msg == f"{path}:3: {message}"


def test_simulated_station_config_refuses_unknown_settings():
    with pytest.raises(ValueError, match=r"unknown simulated station setting\(s\) \['speeed'\]"):
        simulated_station_config(speeed=2)


def test_station_file_with_real_drivers_runs_a_procedure(tmp_path):
    """The station-file path (drivers built from their options, wall clock), pointed at emulated devices."""
    from sim import physics
    from sim.odrive_device import EmulatedODrive
    from sim.xsens_device import serial_emulator_on_tempdir

    clock = RealClock()
    world = physics.World.default(seed=5)
    channel = uuid.uuid4().hex
    dev_bus = can.Bus(interface="virtual", channel=channel)
    drive = EmulatedODrive(dev_bus, clock=clock, shaft=world.shaft, vel_ramp_rate_rev_s2=2.0).start()
    emulator = serial_emulator_on_tempdir(world.imu_raw, clock)
    emulator.start()
    station_file = tmp_path / "station.yaml"
    station_file.write_text(f"""\
format: benchctl-station/1
id: lab-emulated
imu: {{driver: xsens-serial, port: {emulator.link_path}}}
table: {{driver: odrive-can, interface: virtual, channel: "{channel}", connect_timeout_s: 2.0}}
""")
    proc_file = tmp_path / "tiny.yaml"
    proc_file.write_text("""\
format: benchctl-procedure/1
name: tiny
sample_rate: 100 Hz
mountings:
  - {name: x, axis: "+x", prompt: "x along the shaft",
     steps: [{stop: {duration: 1 s, settle: 0.2 s}}, {spin: {rate: 2 rad/s, duration: 1 s, accel: 4 rad/s^2, settle: 0.3 s}}]}
""")
    try:
        procedure = load_procedure(proc_file)
        config = load_station(station_file)
        with build_station(config, procedure.site) as station:
            assert not station.simulated and station.truth() is None
            result = Runner(procedure, station, tmp_path / "run", operator=AutoOperator(), solve=False).run()
        assert result.exit_code == EXIT_PASS, result.message
        snap = drive.snapshot()
        assert snap.idle
        rec = read_recording(tmp_path / "run")
        assert [s.kind for s in rec.segments] == ["stop", "spin"]
        assert rec.meta["station"]["id"] == "lab-emulated" and rec.meta["station"]["sha256"] == config.sha256
        spin = rec.segments[1]
        assert spin.end - spin.start == pytest.approx(1.0, abs=0.02)
        sl = rec.segment_samples(spin)
        assert abs(rec.gyro[sl]).max(axis=1).mean() == pytest.approx(2.0, abs=0.1)
        events = [json.loads(line)["event"] for line in (tmp_path / "run" / "journal.jsonl").read_text().splitlines()]
        assert events[0] == "run_start" and events[-1] == "run_end"
    finally:
        emulator.close()
        drive.close()
        dev_bus.shutdown()


@pytest.mark.parametrize("check, message", [
    ("{reference: REF-1, every_days: 0}",
     "self_check.every_days: expected {reference: SERIAL, every_days: N > 0, baseline: N >= 2, "
     "false_alarm: 0 < P < 0.5}, got every_days: 0"),
    ("{reference: REF-1, baseline: 1}",
     "self_check.baseline: expected {reference: SERIAL, every_days: N > 0, baseline: N >= 2, "
     "false_alarm: 0 < P < 0.5}, got baseline: 1"),
    ("{reference: REF-1, false_alarm: 5}",
     "self_check.false_alarm: expected {reference: SERIAL, every_days: N > 0, baseline: N >= 2, "
     "false_alarm: 0 < P < 0.5}, got false_alarm: 5"),
    ("{reference: REF-1, every: 7}",
     "self_check: expected {reference: SERIAL, every_days: N > 0, baseline: N >= 2, false_alarm: 0 < P < 0.5} "
     "(baseline and false_alarm optional), got {'reference': 'REF-1', 'every': 7}"),
])
def test_malformed_self_check(tmp_path, check, message):
    path, msg = _error(tmp_path, f"format: benchctl-station/1\nid: sim\nsimulated: {{}}\nself_check: {check}\n")
    assert msg == f"{path}:4: {message}"


def test_self_check_keys(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("format: benchctl-station/1\nid: s\nsimulated: {}\nself_check: {reference: 7, baseline: 6}\n")
    assert load_station(path).self_check == {"reference": "7", "every_days": 7.0, "baseline": 6}
