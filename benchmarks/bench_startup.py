"""How fast the `bopomdp` command starts: its short commands, each run as a fresh process.

Run: .venv/bin/python benchmarks/bench_startup.py [CHECKOUT ...] [--repeat 5]
Each command runs `--repeat` times per checkout (default: this one; give two, e.g. main's
and a branch's, to compare them in one run), as `python -m flight.cli ...` with that
checkout on PYTHONPATH; the runs go round-robin over checkouts and commands, so a change of
the machine's load falls on all of them alike. Prints each command's median wall time and
its ratio to the interpreter floor measured in the same run: `python -c "import numpy"`
(every command imports numpy first), with `python -c pass` beside it. A run that exits
with another status than expected stops the benchmark (a timing of a failure is none).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINES = (("python -c pass", ["-c", "pass"]),
             ("python -c 'import numpy'", ["-c", "import numpy"]))
FLOOR = BASELINES[1][0]
# (name, arguments after `-m flight.cli` ({out}: a fresh folder, {run}: a recorded run),
# expected exit status)
COMMANDS = (
    ("--help", ["--help"], 0),
    ("a refused flag (fly --bogus)", ["fly", "--bogus"], 2),
    ("a refused value (fly --planner nosuch)", ["fly", "--planner", "nosuch"], 2),
    ("view --check RUN", ["view", "--check", "{run}"], 0),
    ("fly --steps 1 --rerun off", ["fly", "--steps", "1", "--rerun", "off", "--quiet",
                                   "--out", "{out}"], 0),
    ("fly --steps 1 (recorded)", ["fly", "--steps", "1", "--quiet", "--out", "{out}"], 0),
    ("experiment, 2 trials, 1 worker", ["experiment", "--trials", "2", "--planners",
                                        "random", "--steps", "2", "--workers", "1",
                                        "--quiet", "--out", "{out}"], 0),
)


def timed(args: list[str], env: dict[str, str], cwd: Path, expect: int) -> float:
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, *args], env=env, cwd=cwd, capture_output=True,
                          text=True, timeout=600)
    wall = time.perf_counter() - t0
    if done.returncode != expect:
        tail = (done.stderr.strip().splitlines() or ["(no stderr)"])[-1]
        raise SystemExit(f"{' '.join(args)} in {env['PYTHONPATH']}: exit {done.returncode}, "
                         f"expected {expect}: {tail}")
    return wall


def environment(checkout: Path) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    env.setdefault("MUJOCO_GL", "egl")
    return env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkouts", nargs="*", type=Path, default=[ROOT],
                    help="repository checkouts to time (default: this one)")
    ap.add_argument("--repeat", type=int, default=5, help="runs per command and checkout")
    a = ap.parse_args()
    checkouts = [c.resolve() for c in a.checkouts]
    for c in checkouts:
        if not (c / "flight" / "cli.py").is_file():
            raise SystemExit(f"{c} is not a checkout of this repository (no flight/cli.py)")
    tmp = Path(tempfile.mkdtemp(prefix="bench_startup-"))
    run = tmp / "recorded"  # what view --check reads: a kinematic flight's recording
    timed(["-m", "flight.cli", "fly", "--link", "kinematic", "--steps", "2", "--quiet",
           "--out", str(run)], environment(checkouts[0]), tmp, 0)
    times: dict[tuple[str, Path], list[float]] = {}
    serial = 0
    for _ in range(a.repeat):
        for checkout in checkouts:
            env = environment(checkout)
            for name, args in BASELINES:
                times.setdefault((name, checkout), []).append(timed(args, env, tmp, 0))
            for name, args, expect in COMMANDS:
                serial += 1
                argv = [s.format(out=tmp / f"out-{serial}", run=run) for s in args]
                times.setdefault((name, checkout), []).append(
                    timed(["-m", "flight.cli", *argv], env, tmp, expect))
    load = os.getloadavg()
    print(f"median wall time of {a.repeat} fresh processes each, s, and its ratio to "
          f"{FLOOR} (load average {load[0]:.1f}, {load[1]:.1f}, {load[2]:.1f}; "
          f"{os.cpu_count()} cores)")
    width = max(len(n) for n, *_ in (*BASELINES, *COMMANDS)) + 2
    head = "".join(f"{c.name[:16]:>18}{'ratio':>8}" for c in checkouts)
    print(f"{'command':<{width}}{head}" + ("    first/last" if len(checkouts) > 1 else ""))
    for name, *_ in (*BASELINES, *COMMANDS):
        medians = [statistics.median(times[(name, c)]) for c in checkouts]
        floors = [statistics.median(times[(FLOOR, c)]) for c in checkouts]
        row = "".join(f"{m:>18.3f}{m / f:>7.2f}x" for m, f in zip(medians, floors, strict=True))
        gain = f"{medians[0] / medians[-1]:>13.2f}x" if len(checkouts) > 1 else ""
        print(f"{name:<{width}}{row}{gain}")


if __name__ == "__main__":
    main()
