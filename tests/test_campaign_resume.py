"""A fault campaign SIGKILLed mid-run and resumed (`bopomdp faults --resume DIR`) writes the
files of a campaign never killed: faults.csv and faults.md byte for byte, every run's
outcome, and each run's logs (the one the kill cut short is flown again from its start).
The kill is timed by events: a run's outcome line, then the next run's first logged step."""

from __future__ import annotations

import csv
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from flight.cli import main
from flight.experiments.campaign import case_folder
from flight.experiments.campaign_record import OUTCOMES_FILE
from tests.support import csv_rows, sigkill_when_logged
from twin.faults import parse_fault

SPIKES = "range-spikes:start=2,duration=3,strength=0.5"
# Three short twin missions, one at a time (so the order of the runs is known): the
# fault-free one, the spikes, a gust.
CAMPAIGN = ["faults", "--seeds", "1", "--steps", "3", "--iterations", "2", "--depth", "1",
            "--fault", SPIKES, "--fault", "wind-gust:start=2,duration=3,strength=3",
            "--workers", "1", "--quiet"]
TABLES = ("faults.csv", "faults.md")


def _outcomes(out: Path) -> list[str]:
    return (out / OUTCOMES_FILE).read_text().splitlines()


def _kill_mid_second_run(out: Path) -> None:
    """Run the campaign in a child and SIGKILL it once the first run's outcome is logged
    and the second run has logged a step (its start row and one step: steps.csv's rows)."""
    second = out / case_folder(parse_fault(SPIKES), 0) / "steps.csv"
    sigkill_when_logged([*CAMPAIGN, "--out", str(out)], second, 2)


def test_a_killed_campaign_resumes_to_the_unkilled_files(tmp_path, capsys):
    reference = tmp_path / "reference"
    out = tmp_path / "killed"
    # The killed campaign, a child, runs while this process runs the unkilled one.
    with ThreadPoolExecutor(1) as pool:
        killed = pool.submit(_kill_mid_second_run, out)
        assert main([*CAMPAIGN, "--out", str(reference)]) == 0
        killed.result()
    assert not any((out / name).exists() for name in TABLES)
    assert len(_outcomes(out)) == 1  # the fault-free run's; the spikes' was cut short
    cut = out / case_folder(parse_fault(SPIKES), 0)
    assert 1 < csv_rows(cut / "steps.csv") < 4  # its logs stop mid-flight

    assert main(["faults", "--resume", str(out), "--workers", "1", "--quiet"]) == 0
    capsys.readouterr()
    for name in TABLES:
        assert (out / name).read_bytes() == (reference / name).read_bytes(), name
    assert _outcomes(out) == _outcomes(reference)  # each outcome once, bit for bit
    cases = sorted(p.name for p in reference.iterdir() if p.is_dir())
    assert cases == sorted(p.name for p in out.iterdir() if p.is_dir()) and len(cases) == 3
    for case in cases:  # the cut run flown again from its start, its old rows gone
        assert ((out / case / "observations.csv").read_bytes()
                == (reference / case / "observations.csv").read_bytes()), case
        assert _steps(out / case) == _steps(reference / case), case


def _steps(folder: Path) -> list[dict]:
    """steps.csv without its wall times (this machine's, not the flight's)."""
    with (folder / "steps.csv").open(newline="") as fh:
        return [{k: v for k, v in r.items() if k not in ("planning_time_s", "fit_time_s")}
                for r in csv.DictReader(fh)]


def test_a_resume_that_changes_the_campaign_is_refused(tmp_path, capsys):
    out = tmp_path / "c"
    (out / "none-seed0").mkdir(parents=True)
    (out / "campaign.json").write_text(json.dumps(
        {"cases": [SPIKES], "seeds": 1, "steps": 3, "iterations": 2, "depth": 1,
         "clearance": 0.15}))
    assert main(["faults", "--resume", str(out), "--steps", "4", "--seeds", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "steps (3 recorded, 4 now)" in err and "seeds (1 recorded, 2 now)" in err
    assert len(err.splitlines()) == 1
    # A new campaign into it: refused, naming --resume.
    assert main([*CAMPAIGN, "--out", str(out)]) == 2
    assert f"--resume {out}" in capsys.readouterr().err
    # An outcome line of a run it does not plan: one line naming it.
    (out / OUTCOMES_FILE).write_text(json.dumps(
        {"fault": "wind-gust", "seed": 0, "status": "completed", "rejected": 0,
         "produced": 1, "logged": 1, "rmse": 0.5, "min_clearance": 1.0}) + "\n")
    assert main(["faults", "--resume", str(out)]) == 2
    assert "does not plan" in capsys.readouterr().err
    (out / OUTCOMES_FILE).write_text('{"fault": "none"}\n')
    assert main(["faults", "--resume", str(out)]) == 2
    assert "line 1 is not a run's outcome" in capsys.readouterr().err


def test_a_full_disk_stops_a_campaign_safely_and_it_resumes(tmp_path):
    """A file-size cap (a full disk) in a child `bopomdp faults`: first under a run's own
    logs (its observations.csv, ~2.9 kB for 1 step of the 20 Hz rangefinder, past a 600 B
    cap), then under the outcome log (3.6 kB: each run's logs, at most ~2.9 kB a file, fit,
    not 24 outcome lines of ~190 B, 4.5 kB). Each stops the campaign with EXIT_SAFE_STOP and
    one line; resumed with room, the unkilled files."""
    from flight.exits import EXIT_SAFE_STOP
    from tests.support import beside_children, limited_bopomdp

    campaign = [*CAMPAIGN[:CAMPAIGN.index("--steps") + 1], "1",
                *CAMPAIGN[CAMPAIGN.index("--steps") + 2:]]
    campaign[campaign.index("--seeds") + 1] = "8"  # 24 runs
    reference = tmp_path / "reference"
    caps = {600: "none-seed0: writing observations.csv: File too large (EFBIG)",
            3600: "writing runs.jsonl: File too large (EFBIG)"}
    outs = {cap: tmp_path / f"capped{cap}" for cap in caps}
    # The capped campaigns, children, run while this process runs the uncapped one.
    unkilled, capped = beside_children(
        lambda: main([*campaign, "--out", str(reference)]),
        *(lambda cap=cap: limited_bopomdp([*campaign, "--out", str(outs[cap])], file_size=cap)
          for cap in caps))
    assert unkilled == 0
    for (cap, words), done in zip(caps.items(), capped, strict=True):
        out = outs[cap]
        assert done.returncode == EXIT_SAFE_STOP, done.stderr
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("bopomdp: error: a full disk"), lines
        assert words in lines[0] and f"--resume {out}" in lines[0], lines[0]
        assert not (out / "faults.csv").exists()
        kept = _outcomes(out)
        assert kept == _outcomes(reference)[:len(kept)]  # whole lines, as the unkilled ones
    for out in outs.values():  # resumed with room
        assert main(["faults", "--resume", str(out), "--workers", "1", "--quiet"]) == 0
        for name in TABLES:
            assert (out / name).read_bytes() == (reference / name).read_bytes(), name


def test_a_killed_campaign_worker_is_one_line_and_the_campaign_resumes(tmp_path, capsys):
    # The OOM killer (here: SIGKILL) taking a worker broke the pool: BrokenProcessPool's
    # traceback, exit 1. The event: the first run's first logged step (its worker is up).
    import os
    import signal
    import subprocess
    import sys
    import time

    from flight.exits import EXIT_PARTIAL
    from tests.support import ROOT, descendants

    out = tmp_path / "killed"
    first = out / case_folder(None, 0) / "steps.csv"
    proc = subprocess.Popen([sys.executable, "-m", "flight.cli", *CAMPAIGN, "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    while csv_rows(first) < 2:
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.01)
    # The pool's workers (the driver's other child is multiprocessing's resource tracker).
    workers = [p for p in descendants(proc.pid)
               if "spawn_main" in Path(f"/proc/{p}/cmdline").read_text()]
    assert workers
    for pid in workers:
        os.kill(pid, signal.SIGKILL)
    err = proc.communicate()[1]
    assert proc.returncode == EXIT_PARTIAL, err
    assert err.count("\n") == 1 and "a campaign worker died" in err, err
    assert f"bopomdp faults --resume {out}" in err and not (out / "faults.csv").exists()
    assert main(["faults", "--resume", str(out), "--workers", "1", "--quiet"]) == 0
    capsys.readouterr()
    assert len(_outcomes(out)) == 3 and (out / "faults.csv").exists()


def test_a_campaign_recorded_with_a_clearance_now_refused_still_resumes(tmp_path):
    # --clearance is now below 0.3 m; a campaign an older version started with 0.5 goes on
    # with the threshold it was started with (the spec, not a flag, gives it).
    from argparse import Namespace

    from flight.commands.faults import campaign_from_args
    from flight.experiments.campaign_record import CampaignSpec

    recorded = CampaignSpec(("wind-gust:start=4,duration=3,strength=2",), 1, 1, 5, 2, 0.5)
    flags = Namespace(seeds=None, steps=None, iterations=None, depth=None, clearance=None,
                      fault=None)
    assert campaign_from_args(flags, recorded).clearance == 0.5
    with pytest.raises(ValueError, match="below 0.3 m"):
        campaign_from_args(Namespace(**{**vars(flags), "clearance": 0.5}), recorded)
