"""`bopomdp faults`: the fault campaign (flight.experiments.campaign) into a run folder:
faults.csv and faults.md, and one sub-folder of logs per run, named by its case; campaign.json
and runs.jsonl (flight.experiments.campaign_record), from which `--resume DIR` runs
what a killed campaign had not finished, then writes the tables an unkilled one writes."""

from __future__ import annotations

import argparse
import csv
import io
import math
import shlex
import sys
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

from flight.config import ConfigError, integer
from flight.exits import EXIT_PARTIAL, EXIT_SAFE_STOP
from flight.experiments.campaign import (
    COLUMNS,
    default_cases,
    doc_text,
    markdown,
    run_campaign,
    tabulate,
    write_doc,
)
from flight.experiments.campaign_record import (
    CAMPAIGN_FILE,
    OUTCOMES_FILE,
    CampaignSpec,
    OutcomeLog,
)
from flight.limits import MAX_DEPTH, MAX_ITERATIONS, MAX_STEPS, MAX_TRIALS, MAX_WORKERS
from flight.mission.build import MIN_CLEARANCE_M
from flight.output.durable import (
    disk_refused,
    disk_words,
    os_error_text,
    refused_errno,
    write_atomic,
)
from flight.output.run_folder import RunFolder, open_folder, refuse_other_runs
from twin.faults import parse_fault

DEFAULTS = {"seeds": 3, "steps": 8, "iterations": 20, "depth": 2, "clearance": 0.15}


def campaign_from_args(args: argparse.Namespace,
                       recorded: CampaignSpec | None = None) -> CampaignSpec:
    """The campaign the flags ask for: each flag given, else the recorded campaign's value
    (a resume), else its default (DEFAULTS; the cases: default_cases)."""
    def value(name: str):
        given = getattr(args, name)
        if given is not None:
            return given
        return getattr(recorded, name) if recorded is not None else DEFAULTS[name]

    limits = {"seeds": MAX_TRIALS, "steps": MAX_STEPS, "iterations": MAX_ITERATIONS,
              "depth": MAX_DEPTH}
    for name, high in limits.items():
        integer(1, high=high).check(f"--{name}", value(name))
    clearance = value("clearance")
    # A resumed campaign keeps the threshold it was started with (an older version took
    # any finite one >= 0): the bound is for a new value.
    high = MIN_CLEARANCE_M if args.clearance is not None or recorded is None else math.inf
    if not (math.isfinite(clearance) and 0 <= clearance < high):
        raise ConfigError(f"--clearance must be >= 0 m and below {MIN_CLEARANCE_M} m (the "
                          f"clearance a mission's altitude must keep over the terrain's "
                          f"highest point, so a fault-free flight is not a crash), "
                          f"got {clearance:g}")
    if args.fault:
        cases = tuple(str(parse_fault(f)) for f in args.fault)
    elif recorded is not None:
        cases = recorded.cases
    else:
        cases = tuple(str(c) for c in default_cases())
    return CampaignSpec(cases, value("seeds"), value("steps"), value("iterations"),
                        value("depth"), float(clearance))


def open_campaign(args: argparse.Namespace) -> tuple[RunFolder, CampaignSpec, OutcomeLog]:
    """The campaign's folder (locked), its spec and its results log: a new campaign's into a
    folder that holds none, or with --resume the recorded one's, the flags checked
    against it and every logged run against its plan."""
    if args.resume is not None:
        if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
            raise ConfigError(f"--out {args.out} differs from --resume {args.resume}")
        folder = open_folder(args.resume, "faults")
        recorded = CampaignSpec.read(folder.path)
        spec = campaign_from_args(args, recorded)
        spec.check_resumes(recorded, folder.path)
        log = OutcomeLog(folder.path)
        log.check_planned({(c, s) for c in ("none", *spec.cases) for s in range(spec.seeds)},
                          folder.path)
        return folder, spec, log
    spec = campaign_from_args(args)
    folder = open_folder(args.out, "faults")
    out = folder.path
    refuse_other_runs(folder, "faults")
    if (out / CAMPAIGN_FILE).exists() or (out / OUTCOMES_FILE).exists():
        raise ConfigError(f"{out} already holds a campaign: resume it with --resume {out}, "
                          f"or choose another --out")
    try:
        spec.write(out)
        return folder, spec, OutcomeLog(out)
    except BaseException:
        folder.discard()
        raise


def run(args: argparse.Namespace, argv: list[str] | None = None) -> int:
    """Run (or resume) the campaign; returns the exit status."""
    integer(1, high=MAX_WORKERS).check("--workers", args.workers)
    if args.doc:
        doc_text(Path(args.doc))  # refused now, not after the campaign
    folder, spec, log = open_campaign(args)
    out = folder.path
    cases = tuple(parse_fault(c) for c in spec.cases)
    seeds = list(range(spec.seeds))
    t0 = time.perf_counter()
    try:  # a full disk under a run's logs, the outcome log or the tables
        try:
            outcomes = run_campaign(cases, seeds, spec.steps, spec.iterations, spec.depth,
                                    spec.clearance, out, args.workers,
                                    progress=not args.quiet, log=log)
        except KeyboardInterrupt:
            print(f"faults: interrupted; every finished run is saved in {out} (continue "
                  f"with: bopomdp faults --resume {out})", file=sys.stderr)
            raise
        except BrokenProcessPool:  # a worker killed (the OOM killer, say): was a traceback
            print(f"bopomdp: error: a campaign worker died mid-run (killed: out of memory?); "
                  f"every finished run is saved in {out}; continue with: bopomdp faults "
                  f"--resume {out}", file=sys.stderr)
            return EXIT_PARTIAL
        finally:
            log.close()
        return _write_tables(args, argv, cases, outcomes, seeds, out, time.perf_counter() - t0)
    except OSError as exc:
        if not disk_refused(exc):
            raise
        return _disk_full(exc, out)


def _disk_full(exc: OSError, out: Path) -> int:
    """A full disk stopped the campaign: one line, EXIT_SAFE_STOP (every finished run is in
    its outcome log, whole up to its last line)."""
    # A run's own logs (flight.experiments.campaign.run_one) say which file, in their words.
    what = (exc.strerror if exc.filename is None
            else f"writing {Path(exc.filename).name}: {os_error_text(exc)}")
    stopped, when = disk_words(refused_errno(what) if exc.filename is None else exc.errno)
    print(f"bopomdp: error: {stopped} stopped the campaign: {what}; every finished run is "
          f"saved in {out}; continue with: bopomdp faults --resume {out} {when}",
          file=sys.stderr)
    return EXIT_SAFE_STOP


def _write_tables(args: argparse.Namespace, argv: list[str] | None,
                  cases: tuple, outcomes: dict, seeds: list[int], out: Path,
                  wall_s: float) -> int:
    """faults.csv and faults.md (and --doc's table) from every run's outcome."""
    rows = tabulate(cases, outcomes, seeds)
    base = [outcomes[("none", s)] for s in seeds]
    md = markdown(rows, float(np.mean([b.rmse for b in base])))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(out / "faults.csv", buf.getvalue())
    write_atomic(out / "faults.md", md)
    lost_base = sum(b.lost for b in base)
    crashed_base = sum(b.status == "crashed" for b in base)
    print(md, end="")
    print(f"fault-free: {len(base)} runs, {crashed_base} crashed, {lost_base} observations "
          f"lost; {len(outcomes)} runs in {wall_s:.0f} s; wrote {out}")
    if args.doc:
        cmd = "bopomdp " + shlex.join(argv if argv is not None else sys.argv[1:])
        write_doc(Path(args.doc), md, cmd)
    return 0
