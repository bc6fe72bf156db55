"""`bopomdp experiment`: the flags become a RunPlan (one experiment, or a sweep), run into a
run folder by flight.experiments.run; or Figure compTraj with --figure behaviour.

Flags override a --config mission TOML, which overrides the experiment's defaults (the
paper's second experiment); with --resume, the recorded plan is the base and a flag that
would change it is refused (by run_plan).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, fields
from pathlib import Path

from flight.config import ConfigError, load_toml
from flight.exits import EXIT_PARTIAL, EXIT_SAFE_STOP
from flight.experiments.behaviour import FIGURE, run_behaviour
from flight.experiments.config import (
    BEHAVIOUR_DEFAULTS,
    DEFAULT_PLANNERS,
    DEFAULT_TRIALS,
    EXPERIMENT_DEFAULTS,
    GRID_MISSION_KEYS,
    OPTIONAL_AXES,
    ExperimentConfig,
    SweepSpec,
)
from flight.experiments.executors import RunOptions
from flight.experiments.outputs import display_name, format_interval
from flight.experiments.plan import RunPlan, read_plan
from flight.experiments.run import DiskFullStop, run_plan
from flight.mission.config import LEARNING_FLAGS, MissionConfig
from flight.output.run_folder import open_folder

# Flags that are a sweep file's grid axes: not allowed beside --sweep.
SWEEP_TRIALS = next(f.metadata["rule"] for f in fields(SweepSpec) if f.name == "trials")
GRID_FLAGS = {"terrain": "terrains", "kappa": "kappas", "depth": "depths",
              "sigma": "sigmas", "planners": "planners"}


def _given(args: argparse.Namespace, name: str) -> bool:
    return getattr(args, name, None) is not None


def experiment_from_args(args: argparse.Namespace,
                         base: ExperimentConfig | None = None) -> ExperimentConfig:
    """ExperimentConfig from parsed flags: flags > --config TOML > `base` (a resumed run's
    config) or the experiment defaults."""
    if base is not None:
        mission_doc = asdict(base.mission)
    else:
        mission_doc = dict(BEHAVIOUR_DEFAULTS if args.figure == "behaviour"
                           else EXPERIMENT_DEFAULTS)
    if args.config is not None:
        mission_doc.update(load_toml(args.config))
    source = args.config or "experiment"
    mission = MissionConfig.from_dict(mission_doc, source=source, terrain=args.terrain,
                                      terrain_size=args.terrain_size, steps=args.steps,
                                      kappa=args.kappa, sigma=args.sigma, depth=args.depth,
                                      iterations=args.iterations, seed=args.seed,
                                      **{key: getattr(args, key) for key in LEARNING_FLAGS})
    if args.planners is not None:
        planners = tuple(p.strip() for p in args.planners.split(",") if p.strip())
    else:
        planners = base.planners if base is not None else DEFAULT_PLANNERS
    trials = (args.trials if args.trials is not None
              else base.trials if base is not None else DEFAULT_TRIALS)
    link = (args.link if args.link is not None
            else base.link if base is not None else "kinematic")
    return ExperimentConfig(mission=mission, planners=planners, trials=trials,
                            workers=args.workers,
                            pit_radius=base.pit_radius if base is not None else None,
                            link=link)


def _runs_as_given(doc: dict, args: argparse.Namespace) -> dict:
    """The sweep file's keys with --trials in place of its own (checked first): the file is
    validated on its own, but its runs are counted with the trials that will run."""
    if not _given(args, "trials"):
        return doc
    if "trials" in doc:
        try:
            SWEEP_TRIALS.check("trials", doc["trials"])
        except ConfigError as exc:
            raise ConfigError(f"{args.sweep}: {exc}") from None
    return {**doc, "trials": args.trials}


def sweep_from_args(args: argparse.Namespace, base: SweepSpec | None = None) -> SweepSpec:
    """SweepSpec from --sweep FILE (or `base`, a resumed sweep) with --trials, --steps,
    --seed, --iterations, --terrain-size and --config (mission keys) over it."""
    for flag, key in GRID_FLAGS.items():
        if _given(args, flag):
            raise ConfigError(f"--{flag} conflicts with a sweep (the sweep file's {key!r} "
                              f"sets it)")
    if args.figure is not None:
        raise ConfigError("--figure cannot be combined with a sweep")
    if args.sweep is None:
        doc = base.to_dict()
    else:
        doc = load_toml(args.sweep)
        SweepSpec.from_dict(_runs_as_given(doc, args), source=args.sweep)  # the file's errors
    doc = dict(doc)
    for key in ("trials", "steps", "seed", "link"):
        if _given(args, key):
            doc[key] = getattr(args, key)
    mission = dict(doc.get("mission", {}))
    # The keys the sweep's own axes set, by axis: a flag or --config key setting one is
    # named as given (it reached the [mission] check below as "[mission] may not set").
    swept = {key: axis for axis, key in OPTIONAL_AXES.items() if doc.get(axis) is not None}
    if args.config is not None:
        given = load_toml(args.config)
        for key in given:
            if key in swept or key in GRID_MISSION_KEYS:
                raise ConfigError(f"{args.config}: {key!r} conflicts with a sweep (the sweep "
                                  f"sets it{f' by its {swept[key]!r}' if key in swept else ''}"
                                  f"; give it in the sweep file)")
        mission.update(given)
    if _given(args, "iterations"):
        mission["iterations"] = args.iterations
    for key in ("terrain_size", *LEARNING_FLAGS):
        if _given(args, key):
            if key in swept:
                raise ConfigError(f"--{key.replace('_', '-')} conflicts with a sweep (the "
                                  f"sweep's {swept[key]!r} sets it)")
            mission[key] = getattr(args, key)
    if mission:
        doc["mission"] = mission
    return SweepSpec.from_dict(doc, source=args.sweep or "sweep")


def options_from_args(args: argparse.Namespace) -> RunOptions:
    """How to execute, from --executor, --address, --workers, --retries."""
    return RunOptions(executor=args.executor, address=args.address, workers=args.workers,
                      retries=args.retries)


def plan_from_args(args: argparse.Namespace) -> tuple[RunPlan, str | None, bool]:
    """(RunPlan, run folder or None for a new default one, resume?) from the flags; with
    --resume, the recorded plan with any defining flags applied (run_plan then refuses it
    if they changed it)."""
    if args.resume is not None:
        out = args.resume
        if args.out is not None and Path(args.out).resolve() != Path(out).resolve():
            raise ConfigError(f"--out {args.out} differs from --resume {args.resume}")
        if args.figure is not None:
            raise ConfigError("--figure cannot be resumed")
        recorded = read_plan(out)
        if recorded.sweep is not None or args.sweep is not None:
            if recorded.sweep is None:
                raise ConfigError(f"cannot resume {out}: it holds a single experiment, not "
                                  f"the sweep {args.sweep}")
            return RunPlan.of_sweep(sweep_from_args(args, recorded.sweep)), out, True
        return RunPlan.single(experiment_from_args(args, base=recorded.cells[0].config)), \
            out, True
    if args.sweep is not None:
        return RunPlan.of_sweep(sweep_from_args(args)), args.out, False
    return RunPlan.single(experiment_from_args(args)), args.out, False


def run(args: argparse.Namespace) -> int:
    """Run `bopomdp experiment`; returns the exit status (1 if some run failed after its
    retries: every other run finished and its files are written; EXIT_SAFE_STOP when a
    full disk stopped it, every finished run saved, in one line)."""
    if args.figure == "behaviour" and args.resume is None and args.sweep is None:
        config = experiment_from_args(args)
        folder = open_folder(args.out, "behaviour")
        try:
            run_behaviour(config.mission, folder.path, progress=not args.quiet)
        except BaseException:
            folder.discard()
            raise
        print(f"wrote {folder.path / FIGURE}")
        return 0
    plan, out, resume = plan_from_args(args)
    try:
        folder, result = run_plan(plan, out, options_from_args(args),
                                  progress=not args.quiet, resume=resume)
    except DiskFullStop as exc:
        print(f"bopomdp: error: {exc}", file=sys.stderr)
        return EXIT_SAFE_STOP
    if plan.sweep is not None:
        print(f"wrote {len(plan.cells)} cells and {folder}/sweep.md, sweep.csv, sweep.json "
              f"in {result['wall_time_s']:.1f} s")
        listed = "sweep.json"
    else:
        for name, entry in result["planners"].items():
            print(f"{display_name(name):>16}: RMSE {format_interval(entry['rmse'])} m, "
                  f"WRMSE {format_interval(entry['wrmse'])} m, MNLL "
                  f"{format_interval(entry['mnll'])}, accumulated reward "
                  f"{format_interval(entry['accumulated_reward'])}")
        print(f"wrote {folder}/trials.csv, trial_metrics.csv, summary.json, table1.md, "
              f"accumulated_reward.png in {result['wall_time_s']:.1f} s")
        listed = "summary.json"
    failures = result["failures"]
    if failures:
        print(f"experiment: {len(failures)} run(s) failed after their retries (listed in "
              f"{listed}); resume with --resume {folder} to try them again", file=sys.stderr)
        return EXIT_PARTIAL
    return 0
