"""`bopomdp compare`: two experiment runs' planners paired trial by trial. The figures are
checked against scipy's own tests on the runs' trial_metrics.csv (the files the experiment
wrote, read here with csv, not through the module compared); refusals are one line and
exit 2; the folders are only read."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from flight.cli import main

# Small, quick experiments on the point robot: 5 trials of 6 steps (at depth 3, so that 40
# iterations build another tree than 300: at depth 2 both complete theirs, the same flights).
BASE = ["experiment", "--trials", "5", "--steps", "6", "--workers", "1", "--quiet"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("compare")
    argvs = {
        "a": ["--planners", "bopomdp,myopic"],
        "fewer": ["--planners", "bopomdp", "--iterations", "40"],
        "kappa": ["--planners", "bopomdp", "--kappa", "10"],
        "steps": ["--planners", "bopomdp", "--steps", "5"],
        "seed": ["--planners", "bopomdp", "--seed", "7"],
    }
    out = {}
    for name, extra in argvs.items():
        out[name] = root / name
        assert main([*BASE, *extra, "--out", str(out[name])]) == 0
    return out


def _metrics(run: Path, planner: str) -> dict[int, dict[str, float]]:
    with (run / "trial_metrics.csv").open(newline="") as fh:
        return {int(r["trial"]): {k: float(r[k]) for k in ("rmse", "wrmse", "mnll",
                                                          "accumulated_reward")}
                for r in csv.DictReader(fh) if r["planner"] == planner}


def _compare_json(capsys, *argv: str) -> dict:
    assert main(["compare", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_differences_are_scipys_on_the_trials_files(runs, capsys):
    doc = _compare_json(capsys, str(runs["a"]), "bopomdp", str(runs["fewer"]), "bopomdp")
    a, b = _metrics(runs["a"], "bopomdp"), _metrics(runs["fewer"], "bopomdp")
    assert doc["paired"]["n"] == 5
    assert doc["differ"] == {"iterations": [300, 40]}
    for key in ("accumulated_reward", "rmse", "wrmse", "mnll"):
        d = np.array([a[t][key] - b[t][key] for t in range(5)])
        entry = doc["paired"][f"{key}_diff"]
        half = stats.t.ppf(0.975, 4) * d.std(ddof=1) / np.sqrt(5)
        # The CSV holds repr floats, so the same doubles: only summation order may differ.
        assert entry["mean"] == pytest.approx(d.mean(), rel=1e-12, abs=1e-15)
        assert entry["ci95"] == pytest.approx([d.mean() - half, d.mean() + half],
                                              rel=1e-12, abs=1e-15)
        assert (entry["positive"], entry["negative"]) == (int((d > 0).sum()),
                                                          int((d < 0).sum()))
        assert np.any(d != 0), key  # the fewer iterations flew other flights
        assert entry["wilcoxon_p"] == pytest.approx(stats.wilcoxon(d).pvalue, rel=1e-12)


def test_the_table_names_the_sides_and_what_differs(runs, capsys):
    assert main(["compare", str(runs["a"]), "bopomdp", str(runs["a"]), "myopic"]) == 0
    out = capsys.readouterr().out
    assert "A: bopomdp in" in out and "B: myopic in" in out
    assert "the same settings" in out and "5 paired trials" in out
    rows = [ln.split()[0] for ln in out.splitlines()
            if ln.startswith("  ") and not ln.startswith("   ")]
    assert rows == ["A", "accumulated", "RMSE,", "WRMSE,", "MNLL,"]
    assert main(["compare", str(runs["a"]), "bopomdp", str(runs["fewer"]), "bopomdp"]) == 0
    assert "iterations: 300 in A, 40 in B" in capsys.readouterr().out


def test_another_kappa_leaves_the_reward_out_and_compares_the_maps(runs, capsys):
    doc = _compare_json(capsys, str(runs["a"]), "bopomdp", str(runs["kappa"]), "bopomdp")
    assert doc["paired"]["accumulated_reward_diff"] is None
    assert doc["reward_not_comparable"] == ["kappa"]
    assert doc["differ"]["kappa"] == [5.0, 10.0]
    assert doc["paired"]["rmse_diff"]["mean"] is not None
    assert main(["compare", str(runs["a"]), "bopomdp", str(runs["kappa"]), "bopomdp"]) == 0
    assert "not comparable: kappa differ" in capsys.readouterr().out


@pytest.mark.parametrize("other, planner, message", [
    ("steps", "bopomdp", "do not pair: steps 6 against 5"),
    ("seed", "bopomdp", "do not pair: seed 0 against 7"),
    ("fewer", "myopic", "has no planner 'myopic': it ran bopomdp"),
    ("fewer", "nonesuch", "has no planner 'nonesuch'"),
])
def test_runs_that_do_not_pair_are_refused_in_one_line(runs, capsys, other, planner, message):
    assert main(["compare", str(runs["a"]), "bopomdp", str(runs[other]), planner]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_folders_that_are_not_experiments_are_refused_in_one_line(runs, tmp_path, capsys):
    flight = tmp_path / "flight"
    assert main(["fly", "--link", "kinematic", "--steps", "1", "--depth", "1", "--rerun",
                 "off", "--quiet", "--out", str(flight)]) == 0
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("{not json")
    for folder, message in ((tmp_path / "missing", "is not a folder"),
                            (flight, "is not an experiment's run folder"),
                            (broken, "config.json is unreadable")):
        capsys.readouterr()
        assert main(["compare", str(runs["a"]), "bopomdp", str(folder), "bopomdp"]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err


def test_a_run_still_writing_is_read_not_repaired(runs, tmp_path, capsys):
    """A results log whose last line is cut short (a writer mid-line, or a kill) is compared
    over its whole lines and left byte for byte as it was: compare holds no lock, so it may
    not drop a live writer's line as a resume does."""
    import shutil

    live = tmp_path / "live"
    shutil.copytree(runs["fewer"], live)
    log = live / "results" / "trials.jsonl"
    lines = log.read_bytes().splitlines(keepends=True)
    cut = b"".join(lines[:3]) + lines[3][:40]  # three whole records and a partial one
    log.write_bytes(cut)
    doc = _compare_json(capsys, str(runs["a"]), "bopomdp", str(live), "bopomdp")
    assert doc["paired"]["n"] == 3 and doc["b"]["trials"] == 3
    assert log.read_bytes() == cut


def test_a_sweeps_cell_is_compared_and_its_root_refused(runs, tmp_path, capsys):
    sweep = tmp_path / "sweep.toml"
    # The experiment's defaults, which a sweep's are not (terrain scale 1, learned belief).
    sweep.write_text('terrains = ["two_pits"]\namplitudes = [2.0]\nhypers = ["fixed"]\n'
                     'kappas = [5.0]\ndepths = [3]\nplanners = ["bopomdp"]\ntrials = 5\n'
                     'steps = 6\n')
    out = tmp_path / "sweep"
    assert main(["experiment", "--sweep", str(sweep), "--workers", "1", "--quiet", "--out",
                 str(out)]) == 0
    capsys.readouterr()
    assert main(["compare", str(runs["a"]), "bopomdp", str(out), "bopomdp"]) == 2
    err = capsys.readouterr().err
    assert "is a sweep: name one of its cells" in err, err
    cell = next(p for p in out.iterdir() if p.is_dir() and p.name != "results")
    doc = _compare_json(capsys, str(runs["a"]), "bopomdp", str(cell), "bopomdp")
    # The sweep's cell flies the same trials: bit for bit the same flights.
    assert doc["paired"]["n"] == 5 and doc["differ"] == {}
    assert doc["paired"]["rmse_diff"]["mean"] == 0.0
