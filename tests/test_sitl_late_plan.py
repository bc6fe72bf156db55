"""A plan that comes late on a real vehicle: the vehicle flies on while the mission plans,
and a plan that arrives after the last action's stream has coasted out was made from a pose
the vehicle has left. The link stops the vehicle and the mission plans again from there
(flight.links.protocol.StalePlan), so every action is flown from where it was planned.
Before, the late spline was started as if it had begun when the pose was read: its
setpoints jumped ahead along it, past its end for a long plan, and the vehicle cut
straight across to them."""

from __future__ import annotations

import csv
import json
import math

from flight.cli import main
from tests.support import sitl_process


def test_a_late_plan_is_made_again_from_where_the_vehicle_stopped(tmp_path, capsys):
    # Depth 5 and 3,000 iterations plan for about a second of wall time here, five seconds
    # of the vehicle's at --speed 5: far past the 0.4 s the coast leaves (a machine ten
    # times faster would still take 0.5 s of vehicle time).
    (tmp_path / "m.toml").write_text("iterations = 3000\ndepth = 5\nstart = [0.0, 0.0, 0.0]\n")
    out = tmp_path / "run"
    with sitl_process("--speed", "5", "--start", "0,0") as port:
        assert main(["fly", "--link", f"mavlink://127.0.0.1:{port}", "--steps", "3",
                     "--config", str(tmp_path / "m.toml"), "--rerun", "off",
                     "--out", str(out), "--link-timeout", "5"]) == 0
    err = capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    # Every action after the first follows one (the first starts from the take-off hover,
    # at rest): each of the two was planned late, and again.
    assert summary["late_plans"] == 2, summary["late_plans"]
    assert "2 of the actions were planned again" in err
    # Steps 2 and 3, the late ones (step 1 starts from the take-off hover: its plan cannot
    # be late, and this change does not touch it).
    rows = list(csv.DictReader((out / "steps.csv").open()))[2:]
    assert [r["step"] for r in rows] == ["2", "3"]
    for r in rows:
        miss = math.hypot(float(r["action_end_x"]) - float(r["end_x"]),
                          float(r["action_end_y"]) - float(r["end_y"]))
        # Where the action ended as planned against the vehicle's estimate when its stream
        # ended: the position controller's lag at the 1 m/s cruise (0.10-0.22 m measured),
        # with 0.1 m for the estimate. A late spline started as if on time missed by
        # 0.6-0.8 m.
        assert miss < 0.35, (r["step"], miss)
