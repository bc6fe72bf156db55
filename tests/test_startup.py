"""The command's quick answers (help, version, a refused flag) load none of the heavy
libraries: they were most of `bopomdp --help`'s 1.3 s (benchmarks/bench_startup.py has the
times; here only what is imported, never a clock). And the scipy parts the planner imports
lazily are all loaded by planner.numerics.load(), which a planner calls when made, so that no
decision's timing pays an import."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Each one seconds or tenths of one to import; none is needed to parse a command line.
HEAVY = ("scipy", "filterpy", "mujoco", "rerun", "ray", "pymavlink", "matplotlib", "trimesh",
         "pyarrow")
# Run as `python -m flight.cli ARGS` runs it (the same module, the same main), then list
# the heavy packages loaded, on stderr's last line (stdout is the command's).
PROBE = """
import json, sys
from flight.cli import main
try:
    status = main(sys.argv[1:])
except SystemExit as exc:  # argparse's --help and --version exit
    status = exc.code
heavy = sorted({m.split(".")[0] for m in sys.modules} & set(%r))
print(json.dumps({"status": status, "heavy": heavy}), file=sys.stderr)
"""


def probe(*args: str) -> dict:
    done = subprocess.run([sys.executable, "-c", PROBE % (HEAVY,), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    lines = done.stderr.strip().splitlines()
    return {**json.loads(lines[-1]), "stdout": done.stdout, "stderr": lines[:-1]}


@pytest.mark.parametrize("args", [
    ("--help",), ("--version",), ("fly", "--help"), ("experiment", "--help"),
    ("sitl", "--help"), ("faults", "--help"), ("view", "--help")])
def test_help_and_version_load_no_heavy_library(args):
    out = probe(*args)
    assert out["status"] == 0 and out["stdout"]
    assert out["heavy"] == []


@pytest.mark.parametrize("args", [
    ("--bogus",), ("fly", "--bogus"), ("fly", "--steps", "x"), ("experiment", "--trials", "0"),
    ("fly", "--planner", "nosuch")])
def test_a_refused_command_line_loads_no_heavy_library(args):
    out = probe(*args)
    assert out["status"] == 2
    assert len(out["stderr"]) == 1 and out["stderr"][0].startswith("bopomdp: error: ")
    assert out["heavy"] == []


def test_the_probe_sees_a_heavy_import(tmp_path):
    # The probe itself: a command that flies imports scipy (its planner), and the probe
    # says so (a probe blind to imports would pass the tests above whatever they import).
    out = probe("fly", "--link", "kinematic", "--steps", "1", "--rerun", "off", "--quiet",
                "--out", str(tmp_path / "run"))
    assert out["status"] == 0
    assert "scipy" in out["heavy"] and "mujoco" not in out["heavy"]


def lazy_scipy_imports() -> set[str]:
    """The scipy modules imported inside the planner's functions (not at module level)."""
    found = set()
    for path in sorted((ROOT / "planner").glob("*.py")):
        tree = ast.parse(path.read_text())
        top = set(map(id, tree.body))
        for node in ast.walk(tree):
            if id(node) in top:
                continue
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names if a.name.split(".")[0] == "scipy"}
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("scipy"):
                found.add(node.module)
    return found


def test_numerics_load_imports_every_lazy_scipy_module_of_the_planner():
    wanted = lazy_scipy_imports()
    assert {"scipy.linalg", "scipy.optimize"} <= wanted  # the walk found them
    code = ("import sys, planner.numerics\nplanner.numerics.load()\n"
            f"print(sorted(m for m in {sorted(wanted)!r} if m not in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120, check=True)
    assert done.stdout.strip() == "[]"
