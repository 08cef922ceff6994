"""Property tests (hypothesis): every malformed procedure, station, recording and command-line number that the
generators below can make ends in a located error (the file and the line, or the option) of the reader's own
class, or in a valid result; never another exception, never a hang.

The generators start from valid files and break them the ways people and crashes do: a value replaced by
another type, an out-of-range or non-finite number, a misspelt or missing key, deep nesting, aliases, bytes
inserted, deleted or cut, a CSV row mangled."""

from __future__ import annotations

import argparse
import copy
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from benchctl.plan_check import bound_work_problems, station_plan_problems
from benchctl.procedure import ProcedureError, load_procedure
from benchctl.recording import RecordingError, Segment, read_recording, write_recording
from benchctl.station import StationError, load_station, simulated_station_config

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
SECONDS = 5.0  # "never a hang": any single file is read (or refused) well within this

PROCEDURE = yaml.safe_load((ROOT / "procedures" / "eol-short.yaml").read_text())
STATIONS = [yaml.safe_load((ROOT / "stations" / name).read_text()) for name in ("bench-example.yaml", "sim.yaml")]

# values of every kind a hand-edited file or a broken tool writes
BAD_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-10**30, max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([".nan", ".inf", "-.inf", "1e999", "-1e999", "1e-320", "0", "-0", "1e9", "2000 rad/s",
                     "1e9 s", "1e12 s", "1e-9 rad/s^2", "100.5 Hz", "1e9 Hz", "1 ms", "40 parsecs", "rad/s", "",
                     " ", "2 m/s", "30 rpm", "1 h", "5 %", "9" * 5000, "\u00e9t\u00e9", "+x", "-q"]),
    st.text(max_size=20), st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=5), st.integers(),
                                                                                max_size=2))


def _paths(node, prefix=()):
    """Every path into a nested dict/list document."""
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


def _set(doc, path, value):
    node = doc
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value


def _delete(doc, path):
    node = doc
    for part in path[:-1]:
        node = node[part]
    del node[path[-1]]


@st.composite
def broken_documents(draw, base):
    """``base`` with 1-3 edits: a value replaced, a key deleted, an unknown key added, a subtree nested deep."""
    doc = copy.deepcopy(draw(st.sampled_from(base)) if isinstance(base, list) else base)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        edit = draw(st.sampled_from(["replace", "replace", "delete", "add", "nest"]))
        try:
            if edit == "replace":
                _set(doc, path, draw(BAD_VALUES))
            elif edit == "delete":
                _delete(doc, path)
            elif edit == "add":
                parent = doc
                for part in path[:-1]:
                    parent = parent[part]
                if isinstance(parent, dict):
                    parent[draw(st.sampled_from(["duraton", "ratee", "max_rate", "x", "1", "steps"]))] = draw(BAD_VALUES)
            else:
                value = draw(BAD_VALUES)
                for _ in range(draw(st.integers(1, 100))):
                    value = [value] if draw(st.booleans()) else {"k": value}
                _set(doc, path, value)
        except (KeyError, IndexError, TypeError):
            pass
    return doc


@st.composite
def broken_texts(draw, text: str):
    """``text`` with bytes inserted, deleted, replaced or the file cut short."""
    raw = bytearray(text.encode())
    for _ in range(draw(st.integers(1, 4))):
        if not raw:
            break
        i = draw(st.integers(0, len(raw) - 1))
        edit = draw(st.sampled_from(["insert", "delete", "replace", "cut"]))
        if edit == "insert":
            raw[i:i] = draw(st.binary(min_size=1, max_size=6) | st.sampled_from(
                [b"\xff", b"\x00", b"&a ", b"*a", b"[", b"{", b"!!python/object ", b": ", b"\t", b"- "]))
        elif edit == "delete":
            del raw[i:i + draw(st.integers(1, 8))]
        elif edit == "replace":
            raw[i] = draw(st.integers(0, 255))
        else:
            del raw[i:]
    return bytes(raw)


def _located(message: str, path: Path) -> bool:
    """``file:line: ...`` (or ``file:line, column N (...)``); a file-level error (``file: ...``) only for what
    has no line: an unreadable or oversize file."""
    if re.match(rf"^{re.escape(str(path))}:\d+(:\d+)?[:,] ", message):
        return True
    return bool(re.match(rf"^{re.escape(str(path))}: (cannot read|not a regular file|larger than)", message))


def _timed(fn, *args):
    t0 = time.monotonic()
    try:
        return fn(*args)
    finally:
        assert time.monotonic() - t0 < SECONDS


# ------------------------------------------------------------------------------------------ procedures
def _check_procedure(path: Path) -> None:
    try:
        proc = _timed(load_procedure, path)
    except ProcedureError as exc:
        assert _located(str(exc), path), str(exc)
        return
    # a valid file: what check then does with it must not raise either
    problems = station_plan_problems(proc, simulated_station_config()) + bound_work_problems(proc)
    for problem in problems:
        assert _located(str(problem), path), str(problem)
    assert proc.bench_time_s() >= 0


@SETTINGS
@given(doc=broken_documents(PROCEDURE))
def test_procedure_documents(tmp_path, doc):
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(doc, allow_unicode=True))
    _check_procedure(path)


@SETTINGS
@given(raw=broken_texts((ROOT / "procedures" / "paper-T40.yaml").read_text()))
def test_procedure_bytes(tmp_path, raw):
    path = tmp_path / "p.yaml"
    path.write_bytes(raw)
    _check_procedure(path)


# ------------------------------------------------------------------------------------------ stations
def _check_station(path: Path) -> None:
    try:
        _timed(load_station, path)
    except StationError as exc:
        assert _located(str(exc), path), str(exc)


@SETTINGS
@given(doc=broken_documents(STATIONS))
def test_station_documents(tmp_path, doc):
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(doc, allow_unicode=True))
    _check_station(path)


@SETTINGS
@given(raw=broken_texts((ROOT / "stations" / "bench-example.yaml").read_text()))
def test_station_bytes(tmp_path, raw):
    path = tmp_path / "s.yaml"
    path.write_bytes(raw)
    _check_station(path)


# ------------------------------------------------------------------------------------------ recordings
@pytest.fixture(scope="module")
def recording_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("rec") / "run"
    n = 600
    rng = np.random.default_rng(1)
    t = np.arange(n) / 100.0
    write_recording(run, {"sample_rate_hz": 100.0, "site": {"gravity": 9.81}}, t,
                    np.array([0, 0, 9.81]) + 1e-3 * rng.standard_normal((n, 3)), 1e-3 * rng.standard_normal((n, 3)),
                    [Segment(1, "stop", 0.5, 2.0), Segment(1, "spin", 2.5, 4.0, 2.0), Segment(2, "stop", 4.5, 5.5)],
                    extra={"counter": np.arange(n)})
    return run


def _fresh(tmp_path, source: Path) -> Path:
    run = tmp_path / "r"
    run.mkdir(exist_ok=True)
    for name in ("run.yaml", "imu.csv"):
        (run / name).write_bytes((source / name).read_bytes())
    return run


def _check_recording(run: Path, broken: str) -> None:
    try:
        _timed(read_recording, run)
    except RecordingError as exc:
        assert _located(str(exc), run / broken), str(exc)


@SETTINGS
@given(doc=st.data())
def test_recording_run_yaml_documents(tmp_path, recording_dir, doc):
    run = _fresh(tmp_path, recording_dir)
    base = yaml.safe_load((recording_dir / "run.yaml").read_text())
    (run / "run.yaml").write_text(yaml.safe_dump(doc.draw(broken_documents(base)), allow_unicode=True))
    _check_recording(run, "run.yaml")


@SETTINGS
@given(data=st.data())
def test_recording_run_yaml_bytes(tmp_path, recording_dir, data):
    run = _fresh(tmp_path, recording_dir)
    (run / "run.yaml").write_bytes(data.draw(broken_texts((recording_dir / "run.yaml").read_text())))
    _check_recording(run, "run.yaml")


@SETTINGS
@given(data=st.data())
def test_recording_csv_rows(tmp_path, recording_dir, data):
    """imu.csv with rows mangled: a field replaced by garbage or a non-finite number, fields added or removed,
    a row cut, a time out of order, bytes that are not text."""
    run = _fresh(tmp_path, recording_dir)
    lines = (recording_dir / "imu.csv").read_bytes().split(b"\n")
    for _ in range(data.draw(st.integers(1, 3))):
        k = data.draw(st.integers(0, len(lines) - 2))
        fields = lines[k].split(b",")
        edit = data.draw(st.sampled_from(["field", "add", "drop", "cut", "time", "bytes"]))
        if edit == "field":
            j = data.draw(st.integers(0, len(fields) - 1))
            fields[j] = data.draw(st.sampled_from([b"nan", b"inf", b"-inf", b"", b"x", b"1e999", b"0x10", b"\xff",
                                                   b"1,2", b" 1 ", b"--1"]))
        elif edit == "add":
            fields.append(b"1.0")
        elif edit == "drop" and len(fields) > 1:
            fields.pop()
        elif edit == "cut":
            lines[k] = lines[k][: data.draw(st.integers(0, max(0, len(lines[k]) - 1)))]
            continue
        elif edit == "time" and k > 0:
            fields[0] = b"0.0"
        elif edit == "bytes":
            fields[0] = data.draw(st.binary(min_size=1, max_size=4))
        lines[k] = b",".join(fields)
    (run / "imu.csv").write_bytes(b"\n".join(lines))
    _check_recording(run, "imu.csv")


# ------------------------------------------------------------------------------------------ numbers
def _number_options():
    """(command, option, type) of every bounded number option of every command."""
    from benchctl.cli import COMMANDS, build_parser

    out = []
    for name in COMMANDS:
        sub_parser = build_parser(name)._subparsers._group_actions[0].choices[name]
        for action in sub_parser._actions:
            assert action.type not in (int, float), f"{name} {action.dest}: a bare {action.type.__name__}"
            if hasattr(action.type, "bounds"):
                out.append((name, (action.option_strings or [action.dest])[0], action.type))
    return out


NUMBER_OPTIONS = _number_options()
NUMBER_TEXTS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-10**40, 10**40).map(str),
    st.text(max_size=12), st.sampled_from(["nan", "NaN", "inf", "-inf", "1e999", "1e-999", "0x10", "1_000", "",
                                           " 5", "5 ", "1e308", "-0", "0.0", "4" * 5000, "1.5", "2e3"]))


def test_every_number_option_is_bounded():
    assert len(NUMBER_OPTIONS) >= 20
    names = {(c, o) for c, o, _ in NUMBER_OPTIONS}
    for must in [("run", "--speed"), ("run", "--seed"), ("simulate", "--tilt-deg"), ("crlb", "--harmonics"),
                 ("table", "--rate"), ("table", "--seconds"), ("table", "--accel"), ("imu", "--rate"),
                 ("serve", "--port"), ("results", "--every-days"), ("simulate", "--gyro-range")]:
        assert must in names
    for _, _, parse in NUMBER_OPTIONS:  # only number() types: no bare float/int left on a number option
        assert parse.bounds


@settings(max_examples=400, deadline=None, derandomize=True, database=None)
@given(option=st.sampled_from(NUMBER_OPTIONS), text=NUMBER_TEXTS)
def test_command_line_numbers(option, text):
    command, name, parse = option
    low, high, low_open, integer = parse.bounds
    try:
        value = parse(text)
    except argparse.ArgumentTypeError as exc:
        assert str(exc).startswith(f"{name}: expected a"), str(exc)
        return
    assert math.isfinite(value) and (not integer or isinstance(value, int))
    assert low is None or (value > low if low_open else value >= low)
    assert high is None or value <= high


def test_a_refused_number_is_exit_2_with_the_option_named(capsys):
    from benchctl.cli import main

    for command, name, _ in NUMBER_OPTIONS:
        argv = {"run": ["run", "p.yaml"], "check": ["check", "p.yaml"], "simulate": ["simulate", "p.yaml", "--out", "x"],
                "solve": ["solve", "x"], "crlb": ["crlb", "p.yaml"], "imu": ["imu", "info"],
                "table": ["table", "status"], "results": ["results", "show"], "plan": ["plan", "s.yaml", "--out", "p.yaml"]}.get(command, [command])
        assert main(argv + ([name, "nan"] if name.startswith("-") else ["nan"])) == 2
        assert f"{name}: expected a" in capsys.readouterr().err
