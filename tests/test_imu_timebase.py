"""The time base checked, not trusted (issue 12 item 1), end to end: the emulated MTi corrupts frames so that their
checksum still passes, the drivers repair or drop what disagrees with the counter, the runner journals it and
aborts a stream past the bound; the MTi CAN SampleTime unit (100 us ticks or microseconds) is detected."""

import itertools
import json

import can
import numpy as np
import pytest

from benchctl.clock import VirtualClock
from benchctl.procedure import load_procedure
from benchctl.runner import Runner
from benchctl.operators import AutoOperator
from benchctl.station import build_station, simulated_station_config
from drivers.timebase import TimeBaseError
from drivers.xsens_can import XsensCanImu
from drivers.xsens_serial import XsensSerialImu
from sim.xsens_device import XsensCanEmulator, XsensSerialEmulator
from test_runner import SHORT
from test_xsens_serial import smooth_source

_channels = itertools.count()


@pytest.fixture
def clock():
    return VirtualClock(speed=50)


def serial_run(clock, n, rate=400, **emulator_options):
    emu = XsensSerialEmulator(smooth_source, clock, baudrate=2_000_000, **emulator_options)
    emu.start()
    try:
        with XsensSerialImu(emu.path, baudrate=2_000_000, clock=clock, timeout_s=5.0, min_wall_timeout_s=1.0) as imu:
            imu.configure(rate)
            imu.start()
            samples = [imu.read() for _ in range(n)]
            return emu, imu, samples, imu.take_events()
    finally:
        emu.close()


def test_checksum_valid_time_corruption_every_500_frames_loses_nothing_and_times_stay_exact(clock):
    emu, imu, samples, events = serial_run(clock, 12_000, corrupt_valid_every=500, corrupt_valid_seed=7)
    ticks = np.array([round(s.t * 1e4) for s in samples])
    assert np.all(np.diff(ticks) == 25) and np.array_equal([s.t for s in samples], ticks / 1e4)
    counters = np.array([s.counter for s in samples])
    assert np.all(np.diff(counters) % 65536 == 1) and imu.stats.lost_samples == 0
    corrupted = [c for c in emu.valid_corrupted_counters if counters[0] <= c <= counters[-1]]
    assert len(corrupted) >= 23 and imu.stats.checksum_errors == 0  # the checksum saw nothing
    assert imu.stats.time_repaired == len(corrupted)
    assert sorted(e["counter"] for e in events if e["event"] == "imu_time_repaired") == sorted(corrupted)
    accel = smooth_source(ticks / 1e4)[0]
    np.testing.assert_allclose([s.accel for s in samples], accel, rtol=2.0**-23, atol=1e-7)  # data untouched


def test_checksum_valid_counter_corruption_is_repaired_from_the_time(clock):
    emu, imu, samples, events = serial_run(clock, 4000, corrupt_valid_every=500, corrupt_valid_field="packet_counter")
    counters = np.array([s.counter for s in samples])
    assert np.all(np.diff(counters) % 65536 == 1) and np.all(np.diff([round(s.t * 1e4) for s in samples]) == 25)
    assert imu.stats.counter_repaired >= 7 and imu.stats.lost_samples == 0 and imu.stats.gaps == 0
    assert {e["event"] for e in events} == {"imu_time_counter_repaired"}


def test_a_stream_past_the_bound_raises_naming_it(clock):
    with pytest.raises(TimeBaseError, match=r"of the last 1000 samples .*bound: 10"):
        serial_run(clock, 4000, corrupt_valid_every=50)


# ----------------------------------------------------------------------------------------------- the runner
def test_runner_journals_repairs_and_aborts_a_stream_it_cannot_trust(tmp_path):
    path = tmp_path / "short.yaml"
    path.write_text(SHORT)
    procedure = load_procedure(path)
    station = build_station(simulated_station_config(seed=2), procedure.site, sample_rate_hz=100.0)
    with station:
        # 1 frame in 400 until the first spin, then 1 in 40 (25 in 1000): past the bound of 10 in 1000
        station.imu_emulator.corrupt_valid_every(400, seed=1)
        hook = _SpinHook(lambda: station.imu_emulator.corrupt_valid_every(40, seed=2))
        result = Runner(procedure, station, tmp_path / "run", operator=AutoOperator(), reporter=hook).run()
        assert station.drive_emulator.snapshot().idle
    assert result.status == "aborted" and "not trusted" in result.message and "bound: 10" in result.message
    journal = [json.loads(line) for line in (tmp_path / "run" / "journal.jsonl").read_text().splitlines()]
    repaired = [e for e in journal if e["event"] == "imu_time_repaired"]
    assert len(repaired) >= 3 and all(e["level"] == "warning" and "counter" in e["message"] for e in repaired)
    assert any(e["event"] == "imu_time_untrusted" and e["level"] == "error" for e in journal)


class _SpinHook:
    def __init__(self, action):
        self.action = action

    def event(self, entry):
        if entry["event"] == "rate_reached" and entry.get("rate_rad_s") and self.action:
            self.action, action = None, self.action
            action()

    def progress(self, state):
        pass

    def close(self):
        pass


# ----------------------------------------------------------------------------------------------- CAN time unit
@pytest.fixture
def can_bench(clock):
    channel = f"xsens-can-tb-{next(_channels)}"
    dev_bus = can.Bus(interface="virtual", channel=channel)
    made = []

    def make(unit_device, unit_driver="auto", rate=100):
        emu = XsensCanEmulator(smooth_source, clock, dev_bus, rate_hz=rate, sample_time_unit=unit_device)
        imu = XsensCanImu("virtual", channel, clock=clock, serial="SIM", timeout_s=5.0, min_wall_timeout_s=3.0,
                          sample_time_unit=unit_driver)
        imu.open()
        made.append((emu, imu))
        emu.start()
        return emu, imu

    yield make
    for emu, imu in made:
        imu.close()
        emu.close()
    dev_bus.shutdown()


@pytest.mark.parametrize("unit_device, unit_driver", [("us", "auto"), ("100us", "auto"), ("us", "us")])
def test_can_sample_time_unit_detected_or_stated_and_times_exact(can_bench, unit_device, unit_driver):
    emu, imu = can_bench(unit_device, unit_driver, rate=200)
    imu.configure(200)
    imu.start()
    samples = [imu.read() for _ in range(600)]
    t = np.array([s.t for s in samples])
    assert np.all(np.round(np.diff(t) * 1e6) == 5000) and imu.stats.lost_samples == 0
    np.testing.assert_allclose([s.accel for s in samples], smooth_source(t)[0], atol=2.0**-9)
    assert imu.sample_time_unit == unit_device
    unit_events = [e for e in imu.take_events() if e["event"] == "imu_time_unit"]
    assert unit_events[0]["unit"] == unit_device and unit_events[0]["rate_hz"] == 200


def test_can_stated_unit_that_does_not_fit_is_refused_naming_the_readings(can_bench):
    emu, imu = can_bench("us", "100us")
    imu.configure(100)
    with pytest.raises(Exception, match=r"streams at 1 Hz, 100 Hz expected \(1 Hz if SampleTime counts 100us\)"):
        imu.start()


def test_can_sample_time_unit_stated_in_a_station_file(tmp_path):
    """A station file states the unit (``sample_time_unit: us``): the driver built from it reads a microsecond
    MTi at its exact times and says the unit was stated, not detected."""
    from benchctl.clock import RealClock
    from benchctl.station import load_station

    channel = f"xsens-can-station-{next(_channels)}-{id(tmp_path)}"
    path = tmp_path / "station.yaml"
    path.write_text("format: benchctl-station/1\nid: bench-can\n"
                    f"imu: {{driver: xsens-can, interface: virtual, channel: {channel}, serial: SIM, "
                    "sample_time_unit: us, timeout_s: 5.0}\n"
                    f"table: {{driver: odrive-can, interface: virtual, channel: {channel}-table}}\n")
    config = load_station(path)
    assert config.imu.options["sample_time_unit"] == "us"
    station = build_station(config, {})
    dev_bus = can.Bus(interface="virtual", channel=channel)
    emu = XsensCanEmulator(smooth_source, RealClock(), dev_bus, rate_hz=200, sample_time_unit="us")
    try:
        imu = station.imu
        imu.open()
        emu.start()
        imu.configure(200)
        imu.start()
        t = np.array([imu.read().t for _ in range(100)])
        assert np.all(np.round(np.diff(t) * 1e6) == 5000) and imu.stats.lost_samples == 0
        event = next(e for e in imu.take_events() if e["event"] == "imu_time_unit")
        assert event["unit"] == "us" and "(stated:" in event["message"]
    finally:
        emu.close()
        station.close()
        dev_bus.shutdown()
