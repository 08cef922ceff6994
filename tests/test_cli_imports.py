"""Each command imports only what its own work needs (issue 15 item 2): a fresh interpreter runs the command and
reports ``sys.modules``; the solvers, numba and scipy's heavy packages must not be among them where the command
has no use for them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOLVERS = ("benchctl.calib.fft", "benchctl.calib.ekf", "benchctl.calib.mle", "benchctl.calib.multipos", "numba",
           "scipy.optimize", "scipy.stats")
HEAVY = ("matplotlib", "pandas", "pyarrow", "sqlalchemy", "rich")

_PROBE = """
import contextlib, io, json, sys
from benchctl.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    try:
        code = main(sys.argv[1:])
    except SystemExit as exc:  # --help
        code = exc.code
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def modules_of(*argv: str) -> tuple[int, set[str]]:
    out = subprocess.run([sys.executable, "-c", _PROBE, *argv], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    return report["code"], set(report["modules"])


def loaded(modules: set[str], prefixes) -> list[str]:
    return sorted(m for m in modules if any(m == p or m.startswith(p + ".") for p in prefixes))


def test_help_imports_no_command_and_no_numpy():
    code, modules = modules_of("--help")
    assert code == 0
    assert loaded(modules, SOLVERS + HEAVY + ("numpy", "scipy", "yaml", "benchctl.calib", "benchctl.cli.run")) == []


def test_check_imports_no_solver():
    code, modules = modules_of("check", str(ROOT / "procedures" / "paper-T40.yaml"))
    assert code == 0
    assert "benchctl.calib.crlb" in modules  # check does compute the bound...
    assert loaded(modules, SOLVERS + HEAVY + ("scipy",)) == []  # ...with numpy alone


@pytest.mark.parametrize("argv", [("crlb", "procedures/paper-T40.yaml"), ("run", "--help"), ("solve", "--help"),
                                  ("simulate", "--help")])
def test_small_jobs_import_no_solver(argv):
    code, modules = modules_of(*argv)
    assert code == 0
    assert loaded(modules, SOLVERS + HEAVY) == []
