"""`benchctl table` in a subprocess, over python-can `slcan` on a pty, against an emulated ODrive in this process.

The driver and the emulated drive are in different processes, joined by the emulated serial CAN adapter. Signals
in the middle of a spin must leave the drive at zero rate and idle within the ramp time (a controlled stop, no
axis error); SIGKILL leaves it to the drive's own watchdog.
"""

import signal
import subprocess
import sys
import time
import uuid

import can
import pytest

from sim.odrive_device import ERR_WATCHDOG_TIMER_EXPIRED, EmulatedODrive
from sim.slcan_adapter import SlcanAdapter

RATE, ACCEL = 2.0, 10.0  # rad/s, rad/s^2: 0.2 s ramp
RAMP_S = RATE / ACCEL
LATENCY_S = 0.4  # feed period 0.05 s + estimate period 0.02 s + IDLE confirmation + serial and scheduling slack
WATCHDOG_S = 0.5  # the emulated drive's watchdog timeout, s


@pytest.fixture
def station():
    channel = uuid.uuid4().hex
    dev_bus = can.Bus(interface="virtual", channel=channel)
    drive = EmulatedODrive(dev_bus, watchdog_timeout_s=WATCHDOG_S, heartbeat_period_s=0.1, encoder_period_s=0.02,
                           vel_ramp_rate_rev_s2=5.0, coast_decel_rad_s2=10.0).start()
    adapter = SlcanAdapter(can.Bus(interface="virtual", channel=channel)).start()
    yield drive, adapter
    adapter.close()
    adapter.bus.shutdown()
    drive.close()
    dev_bus.shutdown()


def benchctl_table(adapter, *args):
    cmd = [sys.executable, "-m", "benchctl.cli", "table", *args, "--interface", "slcan", "--channel", adapter.port,
           "--bus-opt", "sleep_after_open=0"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(drive, predicate, timeout_s, what, proc=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        snap = drive.snapshot()
        if predicate(snap):
            return snap
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"benchctl exited {proc.returncode} before {what}:\n{out}\n{err}")
        time.sleep(0.002)
    raise AssertionError(f"{what} not within {timeout_s} s: {drive.snapshot()}")


def spinning(drive, adapter):
    proc = benchctl_table(adapter, "spin", "--rate", str(RATE), "--accel", str(ACCEL), "--seconds", "30")
    wait_for(drive, lambda s: s.rate_rad_s >= RATE * (1 - 1e-6), 15.0, "spin at 2 rad/s", proc)
    time.sleep(0.2)
    return proc


def test_status_across_processes(station):
    drive, adapter = station
    proc = benchctl_table(adapter, "status")
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "rate=+0.0000 rad/s  idle  fault=none" in out
    assert adapter.frames_to_bus > 0 and drive.frames_received > 0


@pytest.mark.parametrize("sig,code,word", [(signal.SIGINT, 2, "SIGINT"), (signal.SIGTERM, 2, "SIGTERM")])  # 2: aborted
def test_signal_brings_the_table_to_rest_and_idle_within_the_ramp_time(station, sig, code, word):
    drive, adapter = station
    proc = spinning(drive, adapter)
    t_sig = time.monotonic()
    proc.send_signal(sig)
    snap = wait_for(drive, lambda s: s.idle, RAMP_S + LATENCY_S, "idle after the signal")
    elapsed = time.monotonic() - t_sig
    if abs(snap.rate_rad_s) > 0.01:
        out, err = proc.communicate(timeout=10)
        raise AssertionError(f"went idle while turning at {snap.rate_rad_s} rad/s; benchctl said:\n{err}")
    assert snap.axis_error == 0, "a controlled stop, not the watchdog or an estop"
    assert snap.input_vel_rev_s == 0.0
    assert elapsed >= RAMP_S * 0.9  # it ramped down, it did not cut the motor
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == code, err
    assert f"({word}): table brought to rest and left idle" in err


def test_sigkill_leaves_it_to_the_drive_watchdog(station):
    drive, adapter = station
    proc = spinning(drive, adapter)
    proc.kill()
    proc.wait(timeout=5)
    snap = wait_for(drive, lambda s: s.idle, WATCHDOG_S + 0.3, "watchdog disarm")
    assert snap.axis_error & ERR_WATCHDOG_TIMER_EXPIRED
    assert WATCHDOG_S <= snap.silence_at_disarm_s <= WATCHDOG_S + 0.1
    wait_for(drive, lambda s: s.rate_rad_s == 0.0, RATE / 10.0 + 0.2, "coast to rest")


# ----------------------------------------------------------------------------------------------- CiA 402
@pytest.fixture
def cia402_station():
    from sim.cia402_device import EmulatedCia402Drive

    channel = uuid.uuid4().hex
    dev_bus = can.Bus(interface="virtual", channel=channel)
    drive = EmulatedCia402Drive(dev_bus, node=1, heartbeat_period_s=0.1).start()
    adapter = SlcanAdapter(can.Bus(interface="virtual", channel=channel)).start()
    yield drive, adapter
    adapter.close()
    adapter.bus.shutdown()
    drive.close()
    dev_bus.shutdown()


def cia402_spinning(drive, adapter):
    proc = benchctl_table(adapter, "spin", "--driver", "cia402", "--rate", str(RATE), "--accel", str(ACCEL),
                          "--seconds", "30")
    deadline = time.monotonic() + 15.0
    while drive.rate_rad_s() < RATE * (1 - 1e-4):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no spin"
        time.sleep(0.005)
    time.sleep(0.2)
    return proc


def test_cia402_sigterm_over_slcan_ends_at_rest_and_disabled(cia402_station):
    drive, adapter = cia402_station
    proc = cia402_spinning(drive, adapter)
    t_sig = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    while drive.state != "SWITCH ON DISABLED":
        assert time.monotonic() - t_sig < RAMP_S + LATENCY_S, f"still {drive.state} at {drive.rate_rad_s()} rad/s"
        time.sleep(0.002)
    assert abs(drive.rate_rad_s()) <= 0.01 and drive.error_code == 0
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 2, err  # aborted (benchctl.errors.EXIT_ABORTED)
    assert "(SIGTERM): table brought to rest and left idle" in err


def test_cia402_sigkill_trips_the_heartbeat_consumer(cia402_station):
    from sim.cia402_device import ERR_HEARTBEAT

    drive, adapter = cia402_station
    proc = cia402_spinning(drive, adapter)
    proc.kill()
    proc.wait(timeout=5)
    t_kill = time.monotonic()
    consumer_s = 0.5  # Cia402Table's default drive_consumer_timeout_s, written to 0x1016:1 on enable
    while drive.state != "FAULT":
        assert time.monotonic() - t_kill < consumer_s + 0.3, f"no consumer fault: {drive.state}"
        time.sleep(0.002)
    assert drive.error_code == ERR_HEARTBEAT
    assert consumer_s <= drive.host_silence_at_fault_s <= consumer_s + 0.1
    while drive.rate_rad_s() != 0.0:
        assert time.monotonic() - t_kill < consumer_s + 1.0, "not braked to rest"
        time.sleep(0.002)
