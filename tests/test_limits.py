"""Bounded resources (issue 17): every size a user's input sets is refused in one line past
its limit (flight.limits), before anything is allocated; and under a small address space
(RLIMIT_AS, a child `bopomdp`) an absurd input is that same line, not a MemoryError
traceback nor a killed process, while a size within the limits that does not fit the
machine is the one-line out-of-memory error."""

from __future__ import annotations

import pytest

from flight.cli import main
from flight.config import ConfigError
from flight.limits import (
    LIMITS,
    MAX_ACTION_S,
    MAX_DEPTH,
    MAX_GRID,
    MAX_ITERATIONS,
    MAX_READINGS,
    MAX_READINGS_SPARSE,
    MAX_SAMPLES,
    MAX_STEPS,
    MAX_TRIALS,
    MAX_WORKERS,
)
from flight.mission.config import MissionConfig
from tests.support import limited_bopomdp

FLY = ["fly", "--link", "kinematic", "--rerun", "off"]
AT_MOST = "must be a positive integer, at most"
# Past the limit by one: the bound itself is what is checked, not a far-off value.
REFUSED = [
    (FLY + ["--steps", str(MAX_STEPS + 1)], {}, f"steps {AT_MOST} 8,192"),
    (FLY + ["--depth", str(MAX_DEPTH + 1)], {}, f"depth {AT_MOST}"),
    (FLY + ["--steps", str(MAX_READINGS // 8 + 1)], {}, "readings is more than"),
    (FLY, {"iterations": MAX_ITERATIONS + 1}, f"iterations {AT_MOST}"),
    (FLY, {"grid": MAX_GRID + 1}, "grid must be an integer >= 2, at most"),
    (FLY, {"samples_per_action": 2, "steps": MAX_READINGS // 2 + 1}, "readings is more than"),
    (FLY, {"reward_points": MAX_SAMPLES + 1}, f"reward_points {AT_MOST}"),
    (FLY, {"belief": "sparse", "samples_per_action": MAX_READINGS_SPARSE // MAX_STEPS + 1,
           "steps": MAX_STEPS}, "more than the sparse belief's limit"),
    (FLY, {"speed": 0.05, "action_length": MAX_ACTION_S * 0.05 + 0.5}, "more than the limit"),
    (FLY + ["--terrain-size", "100000x100000"], {}, "more than 25,000,000 nodes"),
    (["experiment", "--trials", str(MAX_TRIALS + 1)], {}, f"trials {AT_MOST}"),
    (["experiment", "--workers", str(MAX_WORKERS + 1)], {}, f"workers {AT_MOST}"),
    (["faults", "--seeds", str(MAX_TRIALS + 1)], {}, f"--seeds {AT_MOST}"),
    (["fly", "--rerun", "off", "--steps", str(MAX_READINGS // 20 + 1)], {},
     "readings is more than"),  # the twin's 20 readings an action
    (["fly", "--rerun", "off", "--range-rate-hz", "1000"], {}, "more than the limit of 500"),
    # The exhaustive planner's full tree: depth 8 of the five is 488,280 nodes, depth 5 of
    # max_turn_deg 150's eleven 177,155 (depth 10 ran a first step for ever).
    (FLY + ["--planner", "exhaustive", "--depth", "8"], {}, "488,280 tree nodes"),
    (FLY + ["--planner", "exhaustive", "--depth", "5", "--max-turn-deg", "150"], {},
     "depth at most 4"),
    (["experiment", "--planners", "random,exhaustive", "--depth", "8"], {},
     "488,280 tree nodes"),
]


def _args(tmp_path, argv: list[str], keys: dict) -> list[str]:
    argv = [*argv, "--out", str(tmp_path / "out")]
    if keys:
        path = tmp_path / "limits.toml"
        path.write_text("".join(f"{k} = {v!r}\n" for k, v in keys.items()))
        argv += ["--config", str(path)]
    return argv


@pytest.mark.parametrize(("argv", "keys", "message"), REFUSED)
def test_a_size_past_its_limit_is_one_line(tmp_path, capsys, argv, keys, message):
    assert main(_args(tmp_path, argv, keys)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("bopomdp: error: ") and message in err
    assert not (tmp_path / "out").exists()  # refused before the run folder


def test_the_sparse_belief_takes_the_flights_an_exact_one_cannot():
    # issue 13's dense flight: 200 steps of 64 readings, past the exact GP's factor limit
    dense = {"steps": 200, "samples_per_action": 64}
    with pytest.raises(ConfigError, match='use belief = "sparse"'):
        MissionConfig(**dense).check_readings("kinematic")
    MissionConfig(**dense, belief="sparse").check_readings("kinematic")
    # ... and its twin flight, 10 minutes at 20 Hz: 600 steps of 1 s, 20 readings each
    ten_minutes = {"steps": 600, "range_rate_hz": 20.0}
    with pytest.raises(ConfigError, match="600 x 20 readings"):
        MissionConfig(**ten_minutes).check_readings("twin")
    MissionConfig(**ten_minutes, belief="sparse").check_readings("twin")
    MissionConfig(**ten_minutes).check_readings("kinematic")  # 8 an action: 4,800


def test_the_twin_readings_follow_the_rate_and_the_action_s_duration():
    # readings an action = its seconds (action_length / speed) x the rate, rounded up
    assert MissionConfig().readings_per_action("twin") == 20
    assert MissionConfig(range_rate_hz=26.1, action_length=0.75,
                         speed=0.5).readings_per_action("twin") == 40  # 1.5 s x 26.1
    assert MissionConfig(samples_per_action=64).readings_per_action("kinematic") == 64
    # A flight that is within the limit on the kinematic link is refused on the twin's:
    # 1,000 steps x 20 readings > 8,192, 1,000 x 8 is not.
    config = MissionConfig(steps=1000)
    config.check_readings("kinematic")
    with pytest.raises(ConfigError, match="1000 x 20 readings"):
        config.check_readings("twin")
    with pytest.raises(ConfigError, match="more than the limit of 1,000"):
        MissionConfig(range_rate_hz=500.0, action_length=3.0).check_readings("twin")
    with pytest.raises(ConfigError, match="range_rate_hz 501 is more than the limit"):
        MissionConfig(range_rate_hz=501.0)
    with pytest.raises(ConfigError, match="less than one reading an action"):
        MissionConfig(range_rate_hz=0.5)
    # speed 1e308 m/s: it said "raise it to at least 1e+308 Hz", past the rate's own limit.
    with pytest.raises(ConfigError, match="lower speed or lengthen action_length"):
        MissionConfig(speed=1e308)
    with pytest.raises(ConfigError, match="range_rate_hz"):
        MissionConfig(range_rate_hz=0.0)


def test_the_exhaustive_planners_deepest_trees_within_the_limit_are_taken():
    # The limit's own edge: depth 7 of the five (97,655 nodes), 4 of the eleven (16,104).
    MissionConfig(planner="exhaustive", depth=7)
    MissionConfig(planner="exhaustive", depth=4, max_turn_deg=150.0)
    MissionConfig(planner="exhaustive", depth=7, max_turn_deg=150.0, discrete_turn_deg=60.0)
    MissionConfig(planner="bopomdp", depth=MAX_DEPTH)  # MCTS builds only what it visits


def test_the_limits_are_in_the_help(capsys):
    for command in ("fly", "experiment"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert all(f"{name} <=" in text for name, _ in LIMITS), command


# 1 GiB of address space: the command's imports fit in half of it (measured), a
# 25-million-node terrain's arrays (200 MB each, several of them) do not.
SMALL_MACHINE = 1 << 30


def test_an_absurd_input_on_a_small_machine_is_refused_in_one_line(tmp_path):
    for argv, keys, message in (REFUSED[0], REFUSED[8], REFUSED[9]):
        done = limited_bopomdp(_args(tmp_path, argv, keys), address_space=SMALL_MACHINE)
        assert done.returncode == 2, done.stderr  # not killed (negative), not a traceback
        assert done.stderr.count("\n") == 1 and message in done.stderr, done.stderr


def test_a_terrain_within_the_limits_too_large_for_the_machine_is_one_line(tmp_path):
    # 499 x 499 m at 0.1 m: 24.9 million nodes, under MAX_TERRAIN_NODES.
    done = limited_bopomdp(_args(tmp_path, FLY + ["--terrain-size", "499x499", "--steps",
                                                  "1"], {}), address_space=SMALL_MACHINE)
    assert done.returncode == 2, done.stderr
    assert done.stderr == ("bopomdp: error: out of memory (a terrain, an area or a flight "
                           "too large for this machine)\n")


def test_a_sweep_past_the_runs_limit_is_one_line(tmp_path, capsys):
    # 2,400 cells x 5 planners x 10,000 trials: every axis within its own limit, the product
    # 120 million jobs, which grew past 3 GB in a minute before anything ran.
    from flight.limits import MAX_RUNS

    sweep = tmp_path / "sweep.toml"
    sweep.write_text('terrains = ["two_pits", "diagonal"]\nkappas = [1, 2, 3, 4, 5, 6, 7, 8, 9, '
                     '10]\ndepths = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]\nplanners = ["random", '
                     '"sbo", "myopic", "bopomdp", "explorer"]\nsigmas = ["std", "var"]\n'
                     'sizes = ["10x10", "11x11", "12x12"]\nhypers = ["fixed", "learned"]\n'
                     f'trials = {MAX_TRIALS}\n')
    assert main(["experiment", "--sweep", str(sweep), "--quiet", "--out",
                 str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"more than the limit of {MAX_RUNS:,}" in err, err
    assert not (tmp_path / "out").exists()


def test_a_sweep_the_trials_flag_brings_under_the_runs_limit_is_taken(tmp_path, capsys):
    # 2 terrains x 3 kappas x 5 planners x the file's 10,000 trials is 300,000 runs; with
    # --trials 2 it is 60. The file was validated (runs limit included) before the flag
    # replaced its trials: refused.
    from flight.cli import build_parser
    from flight.commands.experiment import sweep_from_args

    sweep = tmp_path / "sweep.toml"
    grid = ('terrains = ["two_pits", "diagonal"]\nkappas = [1, 2, 3]\ndepths = [1]\n'
            'planners = ["random", "sbo", "myopic", "bopomdp", "explorer"]\n')
    sweep.write_text(grid + f"trials = {MAX_TRIALS}\n")
    args = build_parser().parse_args(["experiment", "--sweep", str(sweep), "--trials", "2"])
    spec = sweep_from_args(args)
    assert spec.trials == 2 and len(spec.cells()) * len(spec.planners) * spec.trials == 60

    def refusal(*flags: str) -> str:
        capsys.readouterr()
        assert main(["experiment", "--sweep", str(sweep), *flags, "--quiet", "--out",
                     str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        return err

    assert "more than the limit" in refusal()  # the file's own trials
    sweep.write_text(grid + 'trials = "ten"\n')  # a bad value in the file is still named
    assert f"{sweep}: trials must be a positive integer" in refusal("--trials", "2")
    assert not (tmp_path / "o").exists()


def test_a_capped_read_holds_at_most_its_limit(tmp_path):
    # One reader for the config/sweep TOML (1 MiB) and the signing key (64 KiB).
    import os
    import threading

    from flight.config import read_capped

    path = tmp_path / "f"
    path.write_bytes(b"x" * 10)
    assert read_capped(path, 10) == b"x" * 10  # exactly the limit: read whole
    assert read_capped(path, 9) is None  # one byte more: refused
    assert read_capped("/dev/zero", 1 << 16) is None  # endless: refused after 64 KiB + 1
    fifo = tmp_path / "pipe"  # a pipe (`--config <(...)`) reads like a file
    os.mkfifo(fifo)
    writer = threading.Thread(target=fifo.write_bytes, args=(b"a = 1\n",))
    writer.start()
    assert read_capped(fifo, 100) == b"a = 1\n"
    writer.join()
    with pytest.raises(IsADirectoryError):
        read_capped(tmp_path, 100)
