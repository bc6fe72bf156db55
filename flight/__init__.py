"""The mission: links to a vehicle, the mission loop, experiments and the `bopomdp` command.

config        how TOML-facing configs are read and validated (ConfigError)
links/        the vehicles a mission flies: kinematic, the MuJoCo twin, MAVLink
mission/      one mapping mission: config, loop, logs, resume, defences
experiments/  trials x planners on a process pool or Ray, sweeps, statistics, Table I,
              the fault campaign
output/       durable files, run folders, progress, the rerun recording, pictures
commands/     what each `bopomdp` subcommand does; cli: argparse and dispatch

One BLAS thread: the planner's products are small (n x n by n x 40) and on a 2-core machine
OpenBLAS's worker threads spin against the physics and each other, making them 5-20x slower
and erratic; a fixed thread count also keeps floating-point sums in one order, so the same
seed gives the same flight bit for bit. It is set here, in the package every entry point
(the command, the experiment workers, Ray tasks, tests) imports first, because OpenBLAS
reads it once, when numpy is first imported; set OPENBLAS_NUM_THREADS yourself to override.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# numpy.random now, not on its first use (numpy imports it lazily, at the first np.random):
# a Ctrl-C landing in its Cython initialisation is swallowed there, and the command went on
# as if none had come (test_interrupt's Ctrl-C at a flight's recorder start: lost in 5 of
# 15 runs once the command's other imports had become lazy; none in 30 with this). 11 ms.
import numpy.random  # noqa: E402,F401


def _quiet_matplotlib_cache_dir() -> None:
    """Drop matplotlib's two stderr lines when HOME is read-only or unset (it then uses a
    temporary cache folder by itself): a flight's stderr is bopomdp's one-line messages."""
    import logging

    def keep(record: logging.LogRecord) -> bool:
        text = str(record.msg)
        return not (text.startswith("mkdir -p failed for path")
                    or text.startswith("Matplotlib created a temporary cache directory")
                    or "is not a writable directory" in text)

    logging.getLogger("matplotlib").addFilter(keep)


_quiet_matplotlib_cache_dir()
