"""The command as a new user meets it: --version, usage hints, help pages, run folders that
are never overwritten by accident and never left behind by a failure, the live viewer
checked before flying, progress that writes no carriage returns into a log, both
recordings of a resumed flight, and readable numbers."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

from flight.cli import main
from flight.experiments.outputs import format_interval
from flight.output import run_folder
from flight.output.progress import Progress
from flight.output.recorder import viewer_executable
from planner.planners import PLANNERS
from tests.support import free_udp_port, stop_flights_after
from twin.faults import FAULTS

FLY = ["fly", "--link", "kinematic", "--terrain", "two_pits", "--planner", "random",
       "--quiet"]


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("bopomdp: error: "), err
    return lines[0]


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"bopomdp {metadata.version('bopomdp-twin')}"


def test_bare_command_says_what_to_type(capsys):
    assert main([]) == 2
    line = _one_error_line(capsys)
    assert "a command is required" in line and "--help" in line
    for command in ("fly", "experiment", "sitl", "faults", "view"):
        assert command in line


@pytest.mark.parametrize(("argv", "says"), [
    (["--terrain-size", "-5x5"], "terrain_size must be two positive lengths"),
    (["--kappa", "-inf"], "kappa must be a non-negative number"),
])
def test_a_value_starting_with_a_minus_reaches_its_own_check(tmp_path, capsys, argv, says):
    # argparse took "-5x5" for a flag: "argument --terrain-size: expected one argument".
    assert main([*FLY, *argv, "--out", str(tmp_path / "o")]) == 2
    line = _one_error_line(capsys)
    assert says in line and "expected one argument" not in line, line


def test_a_start_west_of_the_origin_is_a_value():
    from flight.cli import build_parser

    # `sitl --start -1,0` was refused ("expected one argument"): a start at x = -1 m.
    assert build_parser().parse_args(["sitl", "--start", "-1,0"]).start == "-1,0"
    assert build_parser().parse_args(["sitl", "--start", "-.5,2"]).start == "-.5,2"


def _help(capsys, *argv: str) -> str:
    with pytest.raises(SystemExit):
        main([*argv, "--help"])
    return " ".join(capsys.readouterr().out.split())


def test_help_pages_describe_and_give_defaults(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100000")  # argparse wraps at hyphens otherwise
    fly = _help(capsys, "fly")
    assert "Fly one mapping mission" in fly  # a description, not just the flags
    for name in PLANNERS:  # exhaustive included
        assert name in fly
    for name in FAULTS:
        assert name in fly
    for text in ("actions per flight (default 25)", "(default 0)", "10x10",
                 "(default bopomdp", "(default rbf)", "--force"):
        assert text in fly, text
    exp = _help(capsys, "experiment")
    assert "Trials x planners" in exp
    for text in ("(default 50)", "(default two_pits)", "(default 5)",
                 "default random,sbo,myopic,bopomdp", "exhaustive"):
        assert text in exp, text
    faults = _help(capsys, "faults")
    assert all(name in faults for name in FAULTS)
    assert "named by its case" in faults
    assert "flight-resume.rrd" in _help(capsys, "view")
    assert "PX4-like" in _help(capsys, "sitl")


def test_fly_refuses_a_used_folder_unless_forced(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([*FLY, "--steps", "3", "--out", str(out)]) == 0
    first = (out / "summary.json").read_bytes()
    assert (out / "flight.rrd").exists()
    assert main([*FLY, "--steps", "1", "--out", str(out), "--rerun", "off"]) == 2
    line = _one_error_line(capsys)
    assert "is not empty" in line and "--force" in line
    assert (out / "summary.json").read_bytes() == first  # the finished run is untouched
    # --force replaces the previous flight's files, its recording included (no stale
    # flight.rrd beside a flight that did not record), and keeps anything else.
    (out / "notes.txt").write_text("mine")
    assert main([*FLY, "--steps", "1", "--out", str(out), "--rerun", "off", "--force"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps_flown"] == 1
    assert not (out / "flight.rrd").exists()
    assert (out / "notes.txt").read_text() == "mine"
    # A folder without a flight (another command's run, say) is not --force's to fly into.
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text("{}")
    assert main([*FLY, "--steps", "1", "--out", str(other), "--rerun", "off", "--force"]) == 2
    assert "holds no flight for --force to replace" in _one_error_line(capsys)
    assert sorted(p.name for p in other.iterdir()) == ["config.json"]


def test_default_folders_never_collide(tmp_path, monkeypatch):
    # Two runs started in the same second (the clock pinned to one second).
    monkeypatch.setattr(run_folder.time, "strftime", lambda fmt: "20250101-120000")
    a = run_folder.default_folder("fly", tmp_path)
    b = run_folder.default_folder("fly", tmp_path)
    assert a.path.name == "fly-20250101-120000" and b.path.name == "fly-20250101-120000-2"
    assert a.created and b.created


@pytest.mark.parametrize("argv, message", [
    (["--link", "mavlink://127.0.0.1:{port}", "--link-timeout", "1"], "no heartbeat"),
    (["--fault", "range-spikes"], "--fault needs the twin"),
    (["--rerun", "connect"], "--rerun connect takes one URL"),
])
def test_a_command_that_fails_before_its_first_step_leaves_nothing(tmp_path, capsys,
                                                                    monkeypatch, argv,
                                                                    message):
    argv = [a.format(port=free_udp_port()) for a in argv]
    link = argv if "--link" in argv else ["--link", "kinematic", *argv]
    base = ["fly", "--steps", "1", "--quiet", *link]
    out = tmp_path / "new"
    assert main([*base, "--out", str(out)]) == 2
    assert message in _one_error_line(capsys)
    assert not out.exists()
    # An empty folder given by the user stays, empty.
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main([*base, "--out", str(empty)]) == 2
    capsys.readouterr()
    assert list(empty.iterdir()) == []
    # And the default folder is not left under runs/.
    monkeypatch.chdir(tmp_path)
    assert main(base) == 2
    capsys.readouterr()
    assert not (tmp_path / "runs").exists() or list((tmp_path / "runs").iterdir()) == []


def test_the_viewer_binary_is_found_beside_this_python():
    found = viewer_executable()
    assert found is not None and found.name == "rerun"


def test_rerun_spawn_without_a_viewer_is_refused_before_flying(tmp_path, capsys,
                                                               monkeypatch):
    # A Python with no `rerun` beside it and a PATH without one.
    (tmp_path / "bin").mkdir()
    monkeypatch.setattr(sys, "executable", str(tmp_path / "bin" / "python"))
    monkeypatch.setenv("PATH", str(tmp_path / "bin"))
    assert viewer_executable() is None
    out = tmp_path / "run"
    assert main([*FLY, "--steps", "1", "--rerun", "spawn", "--out", str(out)]) == 2
    assert "needs the rerun viewer" in _one_error_line(capsys)
    assert not out.exists()


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_is_a_bar_on_a_terminal_and_plain_lines_elsewhere():
    log, tty = io.StringIO(), _Terminal()
    for stream in (log, tty):
        bar = Progress(3, "experiment", stream=stream)
        for what in ("a", "b", "c"):
            bar.tick(what)
        bar.note("a retry")
    assert "\r" not in log.getvalue()
    assert log.getvalue().splitlines() == [
        line for line in log.getvalue().splitlines() if line]  # no blank lines
    assert [ln.split(":")[1].strip().split(",")[0] for ln in log.getvalue().splitlines()[:3]] \
        == ["1/3 runs", "2/3 runs", "3/3 runs"]
    assert tty.getvalue().count("\r") == 3 and "[" + "#" * 30 + "]" in tty.getvalue()


def test_experiment_and_behaviour_progress_in_a_log(tmp_path, capsys):
    assert main(["experiment", "--planners", "random,myopic", "--trials", "1", "--steps",
                 "2", "--workers", "1", "--out", str(tmp_path / "e")]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err  # stderr is captured, not a terminal: one plain line per run
    lines = [ln for ln in err.splitlines() if ln.startswith("experiment: ")]
    assert len(lines) == 2
    assert lines[0].startswith("experiment: 1/2 runs") and lines[1].startswith(
        "experiment: 2/2 runs")
    assert main(["experiment", "--figure", "behaviour", "--steps", "2", "--out",
                 str(tmp_path / "b")]) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("behaviour: ")]
    assert len(lines) == 2 and "2/2 flights" in lines[1] and "myopic" in lines[1]
    assert (tmp_path / "b" / "behaviour.png").stat().st_size > 1000


def test_fault_campaign_progress_and_folders_by_case(tmp_path, capsys):
    out = tmp_path / "faults"
    assert main(["faults", "--seeds", "1", "--steps", "1", "--iterations", "2", "--depth",
                 "1", "--fault", "pose-jump:start=1,duration=1,strength=0.5", "--workers",
                 "1", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("faults: ")]
    assert len(lines) == 2 and "2/2 flights" in lines[-1]
    folders = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert folders == ["none-seed0", "pose-jump-0.5-start1s-1s-seed0"]
    for name in folders:
        assert (out / name / "observations.csv").exists()


def test_view_opens_both_recordings_of_a_resumed_flight(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    stop_flights_after(monkeypatch, 2)
    assert main([*FLY, "--steps", "3", "--out", str(out), "--time-limit", "3600"]) == 0
    monkeypatch.undo()
    assert main(["fly", "--resume", str(out), "--quiet"]) == 0
    assert (out / "flight.rrd").exists() and (out / "flight-resume.rrd").exists()
    capsys.readouterr()
    assert main(["view", str(out), "--check"]) == 0
    listing = capsys.readouterr().out
    first, second = listing.split("flight-resume.rrd:")
    assert first.startswith("flight.rrd:")
    assert "/world/belief: 2 rows, 2 steps" in first
    assert "/world/belief: 1 rows, 1 steps" in second  # the resumed part: step 3


def test_resuming_twice_keeps_every_part_of_the_recording(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    stop_flights_after(monkeypatch, 1)
    assert main([*FLY, "--steps", "4", "--out", str(out), "--time-limit", "3600"]) == 0
    stop_flights_after(monkeypatch, 2)
    assert main(["fly", "--resume", str(out), "--quiet", "--time-limit", "3600"]) == 0
    monkeypatch.undo()
    assert main(["fly", "--resume", str(out), "--quiet"]) == 0
    names = sorted(p.name for p in out.glob("*.rrd"))
    assert names == ["flight-resume-2.rrd", "flight-resume.rrd", "flight.rrd"]
    capsys.readouterr()
    assert main(["view", str(out), "--check"]) == 0
    listing = capsys.readouterr().out
    parts = [ln.split(":")[0] for ln in listing.splitlines() if ln.endswith(".rrd:")]
    assert parts == ["flight.rrd", "flight-resume.rrd", "flight-resume-2.rrd"]
    steps = [int(b.split(" steps")[0].rsplit(" ", 1)[1])
             for b in listing.split("/world/belief: ")[1:]]
    assert steps == [1, 1, 2]  # step 1; step 2; steps 3 and 4
    # --force replaces the whole flight, its resumed parts included.
    assert main([*FLY, "--steps", "1", "--out", str(out), "--force"]) == 0
    assert sorted(p.name for p in out.glob("*.rrd")) == ["flight.rrd"]


def test_a_malformed_npy_is_named_without_numpys_pickle_advice(tmp_path, capsys):
    bad = tmp_path / "map.npy"
    bad.write_bytes(b"\x80\x04 not numpy at all")
    assert main([*FLY, "--terrain", str(bad), "--terrain-size", "4x4", "--out",
                 str(tmp_path / "o")]) == 2
    line = _one_error_line(capsys)
    assert "not a .npy file" in line and "pickle" not in line


@pytest.mark.parametrize("mean, half, text", [
    (177.0, 200.0, "177 ± 200"),
    (0.16712, 0.0132, "0.167 ± 0.013"),
    (0.244, 0.12, "0.24 ± 0.12"),
    (-0.4751, 0.0123, "-0.475 ± 0.012"),
    (762.3, 15.4, "762 ± 15"),
    (1234.5, 0.0, "1234 ± 0"),
])
def test_intervals_read_alike_and_never_in_exponent_form(mean, half, text):
    # Expected strings written by hand: two significant digits of the half-width, the mean
    # to the same decimal place.
    assert format_interval({"mean": mean, "ci95": [mean - half, mean + half]}) == text


def test_trial_metrics_are_one_row_per_trial_not_repeated_per_step(tmp_path):
    out = tmp_path / "e"
    assert main(["experiment", "--planners", "random,myopic", "--trials", "2", "--steps",
                 "3", "--workers", "1", "--quiet", "--out", str(out)]) == 0
    steps = (out / "trials.csv").read_text().splitlines()
    assert steps[0] == "planner,trial,step,x,y,heading,reward,accumulated_reward"
    metrics = (out / "trial_metrics.csv").read_text().splitlines()
    assert metrics[0].split(",") == ["planner", "trial", "steps", "rmse", "wrmse", "mnll",
                                     "prior_rmse", "flat_rmse", "accumulated_reward",
                                     "both_pits", "band_fraction", "status",
                                     "rejected_invalid", "rejected_pose", "rejected_stuck",
                                     "rejected_gate"]
    assert len(metrics) == 1 + 2 * 2
    last_step = {tuple(r.split(",")[:2]): r.split(",")[7] for r in steps[1:]}
    for row in metrics[1:]:
        cells = row.split(",")
        assert cells[8] == last_step[(cells[0], cells[1])]  # the final accumulated reward
        assert cells[11:] == ["completed", "", "", "", ""]  # the point robot: no defence
    summary = json.loads((out / "summary.json").read_text())
    rmse = [float(r.split(",")[3]) for r in metrics[1:] if r.startswith("myopic,")]
    assert summary["planners"]["myopic"]["rmse"]["mean"] == pytest.approx(sum(rmse) / 2,
                                                                         rel=1e-12)


def test_folder_names_are_relative_to_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([*FLY, "--steps", "1", "--rerun", "off"]) == 0
    (made,) = (tmp_path / "runs").iterdir()
    assert made.name.startswith("fly-") and (made / "summary.json").exists()
    assert Path(made).is_dir()


def test_a_home_that_cannot_hold_a_cache_adds_nothing_to_stderr(tmp_path):
    # HOME a file (as read-only for matplotlib as a read-only mount, even for root):
    # matplotlib printed two lines about its cache folder on every flight.
    home = tmp_path / "home"
    home.write_text("")
    env = {k: v for k, v in os.environ.items() if k not in ("MPLCONFIGDIR", "XDG_CONFIG_HOME",
                                                           "XDG_CACHE_HOME")}
    env["HOME"] = str(home)
    done = subprocess.run([sys.executable, "-m", "flight.cli", "fly", "--link", "kinematic",
                           "--steps", "1", "--quiet", "--rerun", "off", "--out",
                           str(tmp_path / "o")], capture_output=True, text=True, env=env,
                          check=False, timeout=300)
    assert done.returncode == 0 and done.stderr == "", done.stderr


def test_a_deleted_working_directory_is_named(tmp_path, monkeypatch, capsys):
    # Was "[Errno 2] No such file or directory" (multiprocessing's spawn asks for the
    # working directory), even with --out an absolute path.
    gone = tmp_path / "gone"
    gone.mkdir()
    monkeypatch.chdir(gone)
    gone.rmdir()
    assert main([*FLY, "--steps", "2", "--out", str(tmp_path / "run")]) == 2
    assert "the working directory no longer exists" in _one_error_line(capsys)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("command", [["fly", "--steps", "2"], ["sitl", "--duration", "1"],
                                     ["experiment", "--link", "twin", "--trials", "1"]])
def test_a_mujoco_gl_that_mujoco_refuses_is_named(tmp_path, monkeypatch, capsys, command):
    # Was MuJoCo's RuntimeError traceback from `import mujoco` (fly), or every twin run of
    # an experiment failing after its retries.
    monkeypatch.setenv("MUJOCO_GL", "garbage")
    out = [] if command[0] == "sitl" else ["--out", str(tmp_path / "run")]
    assert main([*command, *out]) == 2
    line = _one_error_line(capsys)
    assert "MUJOCO_GL='garbage' is not a value MuJoCo accepts" in line and "egl" in line
    assert not (tmp_path / "run").exists()


def test_a_mujoco_gl_in_any_case_and_spacing_is_mujocos():
    import os

    from flight.environment import check_mujoco_gl

    saved = os.environ.get("MUJOCO_GL")
    try:
        for value in (" EGL ", "osmesa", "", "off"):  # MuJoCo lower-cases and strips too
            os.environ["MUJOCO_GL"] = value
            check_mujoco_gl()
    finally:
        if saved is None:
            os.environ.pop("MUJOCO_GL", None)
        else:
            os.environ["MUJOCO_GL"] = saved
