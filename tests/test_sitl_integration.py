"""`bopomdp sitl` in a subprocess flown by `bopomdp fly --link mavlink://` over real UDP."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from flight.cli import main
from flight.mission.streams import terrain_stream
from tests.support import free_udp_port, sitl_process
from twin.models.terrain_gen import make_terrain


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_fly_the_sitl_twin_over_udp(tmp_path, capsys, autopilot):
    """Both branches of MavlinkLink end to end: PX4's OFFBOARD (offboard take-off) and
    ArduPilot's GUIDED (NAV_TAKEOFF), the sitl announcing itself as each."""
    stats = tmp_path / "stats.json"
    with sitl_process("--speed", "5", "--start", "0,0", "--stats", str(stats),
                      "--autopilot", autopilot) as port:
        (tmp_path / "m.toml").write_text("iterations = 30\nstart = [0.0, 0.0, 0.0]\n")
        out = tmp_path / "run"
        rc = main(["fly", "--link", f"mavlink://127.0.0.1:{port}", "--steps", "3", "--config",
                   str(tmp_path / "m.toml"), "--rerun", "off", "--out", str(out),
                   "--link-timeout", "5"])
        assert rc == 0
    # One progress line per phase, on stderr.
    phases = [line for line in capsys.readouterr().err.splitlines()
              if line.startswith("mavlink: ")]
    mode = "OFFBOARD" if autopilot == "px4" else "GUIDED"
    assert [p.split()[1] for p in phases] == ["connecting", "PX4" if autopilot == "px4"
                                              else "ArduPilot", "taking", "mapping", "landing"]
    assert phases[1].endswith(f"armed in {mode}")
    terrain = make_terrain("hills", terrain_stream(0))
    rows = list(csv.DictReader((out / "observations.csv").open()))
    # Every DISTANCE_SENSOR message of each action's flight (the sitl's 25 Hz of vehicle
    # time, 1 s or more an action): tests/test_sitl_reading_rate.py counts them exactly.
    assert all(sum(r["step"] == str(k) for r in rows) >= 20 for k in (1, 2, 3))
    ok = [r for r in rows if r["valid"] == "1"]
    assert len(ok) >= len(rows) - 6  # 1 % dropouts in the sensor model
    xy = np.array([[float(r["x"]), float(r["y"])] for r in ok])
    err = np.array([float(r["z"]) for r in ok]) - terrain.height(xy)
    # Tolerances: 2 cm sensor noise, 0.5 cm cm-rounding, ~2 cm estimator error, and the 3
    # degree cone reporting its nearest hit (up to ~8 cm shorter on the hills' slopes at 3 m,
    # so ground reads high: measured mean +4.5 cm, max 11 cm); and now that every message
    # is a reading, those of the first action's ramp from hover, where the vehicle pitches at
    # up to ~1 rad/s and a reading takes the attitude nearest its stamp (up to 20 ms off at
    # 25 Hz): 3 m x 1 rad/s x 0.02 s = 6 cm more (measured max 19 cm over 92 readings).
    assert np.max(np.abs(err)) < 0.25
    assert abs(np.mean(err)) < 0.08
    s = json.loads(stats.read_text())
    assert s["setpoints"] > 30  # the gaps between them are wall time: benchmarks/bench_mavlink.py
    assert s["refused_setpoints"] == 0
    # The vehicle's clock over the wall clock: the sitl never runs ahead of --speed 5 times
    # real time (it paces its physics by it), so the factor is at most 5 whatever the load;
    # 10 % for the clock estimates at the span's two ends. It read 1.7 for a flight at
    # --speed 1 when it divided the boot clock by the time spent in the link's calls.
    rtf = json.loads((out / "summary.json").read_text())["real_time_factor"]
    assert 0 < rtf <= 5 * 1.1


def test_no_heartbeat_is_a_one_line_error(tmp_path, capsys):
    port = free_udp_port()  # nobody listens there
    rc = main(["fly", "--link", f"mavlink://127.0.0.1:{port}", "--steps", "1", "--rerun",
               "off", "--out", str(tmp_path / "r"), "--link-timeout", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    # The progress line of the phase it was in, then the one error line.
    assert err == [f"mavlink: connecting to mavlink://127.0.0.1:{port}",
                   f"bopomdp: error: no heartbeat from mavlink://127.0.0.1:{port} within 1 s"]
    assert not (tmp_path / "r").exists()  # nothing measured: no run folder left behind


def test_unreachable_tcp_is_a_one_line_error(tmp_path, capsys):
    port = free_udp_port()
    rc = main(["fly", "--link", f"tcp:127.0.0.1:{port}", "--steps", "1", "--rerun", "off",
               "--out", str(tmp_path / "r"), "--link-timeout", "1"])
    err = [line for line in capsys.readouterr().err.strip().splitlines()
           if not line.startswith("mavlink: ")]
    assert rc == 2 and len(err) == 1 and err[0].startswith("bopomdp: error:")
