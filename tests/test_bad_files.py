"""Malformed files and numbers end in one located line (file, line, key, what was expected) and exit 2, fast:
alias bombs, deep nesting, bad encodings, NaN/inf, wrong types, devices instead of files, on every reader and
command that takes them."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from benchctl.cli import main
from benchctl.cli.run import _default_run_dir, run_dir_name
from benchctl.runner import new_run_dir

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "procedures" / "paper-T40.yaml"

# 9 levels of 9 aliases: 9^9 = 387 million values once expanded, in under 350 bytes
BOMB = "".join(f"{c}: &{c} [" + ",".join([f"*{p}"] * 9 if p else ['"lol"'] * 9) + "]\n"
               for p, c in zip([""] + list("abcdefgh"), "abcdefghi"))


def _write(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


def _run_dir_with_run_yaml(tmp_path, run_yaml: bytes | str):
    run = tmp_path / "run"
    assert main(["simulate", str(PAPER), "--seed", "2", "--out", str(run)]) == 0
    _write(run, "run.yaml", run_yaml)
    return run


def _fails_located(argv, capsys, where, what, seconds=5.0):
    t0 = time.monotonic()
    code = main([str(a) for a in argv])
    elapsed = time.monotonic() - t0
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and where in err[0] and what in err[0], err
    assert "Traceback" not in err[0]
    assert elapsed < seconds, elapsed
    return err[0]


def test_the_bomb_is_refused_by_every_reader_in_well_under_a_second(tmp_path):
    from benchctl.operators import load_answers
    from benchctl.procedure import ProcedureError, load_procedure
    from benchctl.recording import RecordingError, read_recording
    from benchctl.station import StationError, load_station

    assert len(BOMB) < 350
    path = _write(tmp_path, "bomb.yaml", BOMB)
    run = tmp_path / "run"
    run.mkdir()
    _write(run, "run.yaml", BOMB)
    for read, error in ((load_procedure, ProcedureError), (load_station, StationError), (load_answers, ValueError),
                        (lambda _: read_recording(run), RecordingError)):
        t0 = time.perf_counter()
        with pytest.raises(error, match="aliases expand to more than 200000 values"):
            read(path)
        assert time.perf_counter() - t0 < 0.25


@pytest.mark.parametrize("command", ["check", "run", "crlb", "simulate"])
def test_alias_bomb_procedure_is_refused_at_once(tmp_path, capsys, command):
    path = _write(tmp_path, "bomb.yaml", BOMB)
    argv = [command, path] + {"run": ["--yes", "--out", tmp_path / "r"], "simulate": ["--out", tmp_path / "r"]}.get(
        command, [])
    _fails_located(argv, capsys, f"{path}:", "aliases expand to more than")
    assert not (tmp_path / "r").exists()


def test_alias_bomb_station_answers_and_run_yaml(tmp_path, capsys):
    station = _write(tmp_path, "station.yaml", BOMB)
    _fails_located(["check", PAPER, "--station", station], capsys, f"{station}:", "alias bomb")
    answers = _write(tmp_path, "answers.yaml", BOMB)
    _fails_located(["run", PAPER, "--answers", answers, "--out", tmp_path / "r"], capsys, f"{answers}:",
                   "alias bomb")
    run = _run_dir_with_run_yaml(tmp_path, BOMB)
    _fails_located(["solve", run], capsys, f"{run / 'run.yaml'}:", "alias bomb")
    _fails_located(["run", "--resume", run, "--yes"], capsys, f"{run / 'run.yaml'}:", "alias bomb")


@pytest.mark.parametrize("text, where, what", [
    ("[" * 20000 + "]" * 20000, ":1:65:", "nested deeper than 64 levels"),
    ("a:\n" + "".join("  " * i + "- \n" for i in range(1, 200)), ":", "nested deeper than 64 levels"),
    ("a: &x [1, *x]\n", ":1:11:", "recursive alias *x"),
    ("a: *nothing\n", ":1:4:", "found undefined alias"),
    ("created: 2026-13-45\n", ":1:10:", "cannot read this value (month must be in 1..12)"),
    ("n: " + "9" * 5000 + "\n", ":1:4:", "cannot read this value"),
    ("x: !!python/object:os.system ls\n", ":1:4:", "could not determine a constructor"),
    ("a: 1\n\x00\n", ":2:1:", "character #x0000 is not allowed"),
    ("--- 1\n--- 2\n", ":2:1:", "but found another document"),
    ("a: 1\nb: 2\na: 3\n", ":3:", "duplicate key 'a'"),
])
def test_malformed_yaml_is_located_for_every_reader(tmp_path, capsys, text, where, what):
    path = _write(tmp_path, "p.yaml", text)
    _fails_located(["check", path], capsys, f"{path}{where}", what)
    station = _write(tmp_path, "s.yaml", text)
    _fails_located(["check", PAPER, "--station", station], capsys, f"{station}{where}", what)


def test_malformed_run_yaml_is_located(tmp_path, capsys):
    run = _run_dir_with_run_yaml(tmp_path, "format: benchctl-recording/1\nsample_rate_hz: .nan\nsegments: []\n")
    _fails_located(["solve", run], capsys, f"{run / 'run.yaml'}:2: sample_rate_hz", "expected a finite number")
    _write(run, "run.yaml", "[" * 30000)
    _fails_located(["solve", run], capsys, f"{run / 'run.yaml'}:1:65", "nested deeper")
    _fails_located(["crlb", run], capsys, f"{run / 'run.yaml'}:1:65", "nested deeper")


def test_non_utf8_files_name_the_line_and_column(tmp_path, capsys):
    text = PAPER.read_bytes().replace(b"label side", b"\xe9tiquette side", 1)
    line = text[: text.index(b"\xe9")].count(b"\n") + 1
    path = _write(tmp_path, "latin1.yaml", text)
    _fails_located(["check", path], capsys, f"{path}:{line}:", "not UTF-8 text (byte 0xe9")
    station = _write(tmp_path, "s.yaml", b"format: benchctl-station/1\nid: b\xffnch\nsimulated: {}\n")
    _fails_located(["check", station], capsys, f"{station}:2:6:", "not UTF-8")
    run = _run_dir_with_run_yaml(tmp_path, b"format: benchctl-recording/1\n\xc3(\n")
    _fails_located(["solve", run], capsys, f"{run / 'run.yaml'}:2:1:", "not UTF-8")


def test_devices_directories_and_huge_files_are_refused(tmp_path, capsys):
    _fails_located(["check", "/dev/zero"], capsys, "/dev/zero", "not a regular file")
    _fails_located(["check", tmp_path], capsys, str(tmp_path), "cannot read")
    big = _write(tmp_path, "big.yaml", "# " + "x" * (2 << 20) + "\n")
    _fails_located(["check", big], capsys, str(big), "larger than")


@pytest.mark.parametrize("edit, where, what", [
    (("rate: 2 rad/s", "rate: .nan"), "mountings[0].steps[1].spin.rate", "expected a rate"),
    (("duration: 40 s", "duration: .inf", 1), "mountings[0].steps[0].stop.duration", "expected a duration"),
    (("duration: 40 s", "duration: 1e999 s", 1), "mountings[0].steps[0].stop.duration", "expected a duration"),
    (("duration: 40 s", "duration: [40]", 1), "mountings[0].steps[0].stop.duration", "expected a duration"),
    (("rate: 2 rad/s", "rate: {a: 1}"), "mountings[0].steps[1].spin.rate", "expected a rate"),
    (("sample_rate: 100 Hz", "sample_rate: true"), "sample_rate", "expected a frequency"),
])
def test_wrong_types_and_numbers_in_a_procedure(tmp_path, capsys, edit, where, what):
    text = PAPER.read_text().replace(*edit)
    path = _write(tmp_path, "p.yaml", text)
    _fails_located(["check", path], capsys, f"{path}:", f"{where}: {what}")


@pytest.mark.parametrize("argv, what", [
    (["run", PAPER, "--yes", "--speed", "nan"], "--speed: expected a number >= 0.1 and <= 1000, got 'nan'"),
    (["run", PAPER, "--yes", "--speed", "1e999"], "--speed: expected a number"),
    (["run", PAPER, "--yes", "--seed", "-3"], "--seed: expected a whole number >= 0"),
    (["simulate", PAPER, "--out", "x", "--tilt-deg", "inf"], "--tilt-deg: expected a number >= -90 deg"),
    (["simulate", PAPER, "--out", "x", "--sigma-f", "-0.001"], "--sigma-f: expected a number >= 0 m/s^2"),
    (["crlb", PAPER, "--harmonics", "100000"], "--harmonics: expected a whole number >= 0 and <= 16"),
    (["crlb", PAPER, "--sigma-w", "0"], "--sigma-w: expected a number > 0 rad/s"),
    (["imu", "record", "--port", "sim", "--rate", "1e9"], "--rate: expected a number > 0 Hz and <= 2000 Hz"),
    (["imu", "record", "--port", "sim", "--samples", "1.5"], "--samples: expected a whole number"),
    (["table", "spin", "--channel", "sim", "--rate", "nan", "--seconds", "1"], "--rate: expected a number finite"),
    (["table", "spin", "--channel", "sim", "--rate", "1", "--seconds", "-1"], "--seconds: expected a number > 0 s"),
    (["solve", "x", "--noise", "nan,1e-3"], "expected two noise levels > 0"),
])
def test_command_line_numbers_are_refused_naming_the_option(capsys, argv, what):
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert what in err and "Traceback" not in err


def test_table_spin_beyond_the_drivers_limits_is_refused_before_the_drive_is_touched(capsys):
    """(The limits are the driver's, drivers/table_base.py; the command says them in one line, exit 2.)"""
    assert main(["table", "spin", "--channel", "sim", "--rate", "1e9", "--seconds", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("benchctl table: spin: table rate 1000000000.0 rad/s is beyond the "
                                               "limit max_rate")
    assert main(["table", "spin", "--channel", "sim", "--rate", "1", "--accel", "1e-9", "--seconds", "1"]) == 2
    assert "1e-09" in capsys.readouterr().err


def test_run_directory_names_stay_inside_runs(tmp_path):
    assert run_dir_name("../../x") == "x"
    assert run_dir_name("a/b\\c d") == "a-b-c-d"
    assert run_dir_name("...") == "run" and run_dir_name("") == "run"
    assert len(run_dir_name("y" * 500)) == 64
    for name in ("../../x", "/etc/passwd", "..", "a/../../b", "\x00"):
        path = _default_run_dir(name)
        assert path.parent == Path("runs") and ".." not in path.parts and "/" not in path.name
        served = new_run_dir(tmp_path, name, taken=())  # the web station's runs: the same rule
        assert served.parent == tmp_path and ".." not in served.parts and "\x00" not in served.name, served
