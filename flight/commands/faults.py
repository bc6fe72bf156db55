"""`bopomdp faults`: the fault campaign (flight.experiments.campaign) into a run folder:
faults.csv and faults.md, and one sub-folder of logs per run, named by its case."""

from __future__ import annotations

import argparse
import csv
import io
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from flight.config import ConfigError, integer
from flight.experiments.campaign import (
    COLUMNS,
    default_cases,
    markdown,
    run_campaign,
    tabulate,
    write_doc,
)
from flight.limits import MAX_DEPTH, MAX_ITERATIONS, MAX_STEPS, MAX_TRIALS, MAX_WORKERS
from flight.output.durable import write_atomic
from flight.output.run_folder import open_folder
from twin.faults import parse_fault


def run(args: argparse.Namespace, argv: list[str] | None = None) -> int:
    """Run the campaign; returns the exit status."""
    limits = {"seeds": MAX_TRIALS, "steps": MAX_STEPS, "iterations": MAX_ITERATIONS,
              "depth": MAX_DEPTH, "workers": MAX_WORKERS}
    for name, high in limits.items():
        integer(1, high=high).check(f"--{name}", getattr(args, name))
    if not (math.isfinite(args.clearance) and args.clearance >= 0):
        raise ConfigError(f"--clearance must be >= 0 m, got {args.clearance}")
    cases = (tuple(parse_fault(f) for f in args.fault) if args.fault else default_cases())
    folder = open_folder(args.out, "faults")
    out = folder.path
    seeds = list(range(args.seeds))
    t0 = time.perf_counter()
    try:
        outcomes = run_campaign(cases, seeds, args.steps, args.iterations, args.depth,
                                args.clearance, out, args.workers, progress=not args.quiet)
    except BaseException:
        if not any(out.iterdir()):
            folder.discard()
        raise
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
          f"lost; {len(outcomes)} runs in {time.perf_counter() - t0:.0f} s; wrote {out}")
    if args.doc:
        cmd = "bopomdp " + shlex.join(argv if argv is not None else sys.argv[1:])
        write_doc(Path(args.doc), md, cmd)
    return 0
