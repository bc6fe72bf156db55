"""Setpoint stream timing under full planner load, measured at the receiving sitl side.

Run: .venv/bin/python benchmarks/bench_mavlink.py [--steps 6] [--speed 5]
Prints the largest and 99th-percentile gap between SET_POSITION_TARGET_LOCAL_NED frames the
twin received while in OFFBOARD (target < 100 ms; PX4 drops offboard after 1 s).
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flight.cli import main  # noqa: E402


def run(steps: int, speed: float) -> dict:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tmp = Path(tempfile.mkdtemp())
    stats = tmp / "stats.json"
    proc = subprocess.Popen([sys.executable, "-m", "flight.cli", "sitl", "--port", str(port),
                             "--speed", str(speed), "--start", "0,0", "--stats", str(stats)],
                            stdout=subprocess.DEVNULL)
    try:
        (tmp / "m.toml").write_text("start = [0.0, 0.0, 0.0]\n")  # default: 300 MCTS iterations
        t0 = time.perf_counter()
        rc = main(["fly", "--link", f"mavlink://127.0.0.1:{port}", "--steps", str(steps),
                   "--config", str(tmp / "m.toml"), "--rerun", "off", "--out",
                   str(tmp / "run"), "--quiet"])
        wall = time.perf_counter() - t0
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    out = json.loads(stats.read_text())
    summary = json.loads((tmp / "run" / "summary.json").read_text())
    out.update(rc=rc, wall_s=wall, planning_s=summary["planning_time_s"])
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--speed", type=float, default=5.0)
    a = ap.parse_args()
    r = run(a.steps, a.speed)
    plan = r["planning_s"]
    print(f"steps {a.steps}, sitl speed {a.speed:g}x, exit {r['rc']}, wall {r['wall_s']:.1f} s")
    print(f"planning per step: max {max(plan):.2f} s, mean {sum(plan) / len(plan):.2f} s")
    print(f"setpoints received in OFFBOARD: {r['setpoints']}")
    print(f"gap between setpoints: max {1000 * r['max_gap_s']:.1f} ms, p99 "
          f"{1000 * r['p99_gap_s']:.1f} ms, mean {1000 * r['mean_gap_s']:.1f} ms")
    print(f"bad frames at the vehicle: {r['bad_frames']}")
