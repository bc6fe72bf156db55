"""Every size a user's input sets, checked against a stated limit before anything is
allocated, so that an absurd input is a one-line refusal and not a MemoryError, a killed
process or an hour of swapping. The limits live here (the terrain's grid in twin, which
may not import flight), are shown by `bopomdp fly --help` and README (Limits), and each is
checked where its input is validated: MissionConfig, ExperimentConfig, RunOptions, the
campaign's flags, the twin link.

Each bound is far above any use (the paper flies 3-deep trees, 8 readings an action, tens
of steps) and far below what would exhaust a laptop.
"""

from __future__ import annotations

from twin.models.terrain_gen import MAX_TERRAIN_HEIGHT_M, MAX_TERRAIN_NODES

# The exact GP (belief "exact" or "local") holds an n x n factor for n readings (steps x
# readings an action: the kinematic link's samples_per_action, the twin's range_rate_hz x an
# action's seconds), allocated in doublings, so 8192 readings hold 512 MiB. The sparse map
# holds its inducing points' statistics and 24 bytes a reading: 200,000 readings (the issue's
# 100,000 twice over) are under 5 MB of readings.
MAX_READINGS = 8_192
MAX_READINGS_SPARSE = 200_000
MAX_STEPS = MAX_READINGS  # actions a flight (at least one reading each)
MAX_SAMPLES = 1_000  # readings (or reward points) per action
# The twin's rangefinder fires at a physics step (500 Hz): at most one reading a step.
MAX_RANGE_RATE_HZ = 500.0
MAX_DEPTH = 10  # MCTS look-ahead: a rollout's fantasy belief grows by depth x samples
MAX_ITERATIONS = 100_000  # MCTS iterations a decision: one tree node each
# The exhaustive planner builds every node of the full tree a decision, n + n^2 + ... +
# n^depth for n discrete actions: held to what MCTS may build (depth 10 of the five asked
# for 12 million fantasy steps a decision: it never finished a step).
MAX_EXHAUSTIVE_NODES = MAX_ITERATIONS
MAX_GRID = 500  # evaluation grid points a side: the final posterior is grid^2 x readings
# The twin's reference for one action is sampled at the control rate (500 Hz): an action of
# action_length m at speed m/s lasts action_length / speed s (more in sharp bends).
MAX_ACTION_S = 600.0
MAX_TRIALS = 10_000  # trials (or campaign seeds) per planner: one job each, held in memory
# Runs (cell x planner x trial) of a sweep: one job each, held in memory; the axes multiply
# (a 2,400-cell sweep of 10,000 trials asked for 120 million jobs and grew past 3 GB).
MAX_RUNS = 100_000
MAX_WORKERS = 256  # worker processes of an experiment or campaign
MAX_RETRIES = 100  # further attempts of a failing run
# Magnitudes: a length in metres (altitude, prior mean, kernel length-scale, noise, margin,
# action length; a terrain's heights, checked in twin.models.terrain_gen, which may not import
# flight) within 1,000 km and a variance
# (m^2) within its square, so that squared lengths, slopes and GP variances stay far inside
# double precision (noise_std = 1e200 once overflowed in its square: a traceback; a height
# map of -1e308 m or kappa = 1e308 gave RuntimeWarnings and infinite rewards). A kernel
# length-scale of at least a micrometre: distances are divided by it.
MAX_LENGTH_M = MAX_TERRAIN_HEIGHT_M
MAX_VARIANCE_M2 = MAX_LENGTH_M**2
MIN_LENGTHSCALE_M = 1e-6
# Kappa weighs sigma against the slope in Eq. traj_val_belief; the paper's are 1 to 10, and
# past 1e6 the slope term is below a millionth of the reward (pure exploration) anyway.
MAX_KAPPA = 1e6
# A seed is recorded in run.json and config.json, and JSON readers that hold numbers as
# doubles (jq, JavaScript) keep an integer exactly only up to 2^53 - 1: jq shows a seed of
# 99999999999999999999999999 as 1e+26, a TOML seed = 1e30 is 1000000000000000019884624838656
# (a float), so the seed read back would not be the seed flown.
MAX_SEED = 2**53 - 1
# A learned belief refits every refit_every steps after its first fit: past a flight's most
# steps, no refit ever comes again (refit_every = 1e18 was "never", said no better).
MAX_REFIT_EVERY = MAX_STEPS
# The widest turn at least a degree: a turned action ends within L theta / 2 of the straight
# one (theta in radians; 0.9 % of its length at 1 degree), so below it the discrete set's
# +-turn actions duplicate the straight one (at 1e-300 degrees exactly, in floating point:
# five identical splines) and the continuous turn has nothing to search.
MIN_TURN_DEG = 1.0

LIMITS = (
    ("readings a flight (steps x readings an action), exact belief", MAX_READINGS),
    ("readings a flight, sparse belief", MAX_READINGS_SPARSE),
    ("steps", MAX_STEPS), ("readings or reward points an action", MAX_SAMPLES),
    ("range_rate_hz (the twin's readings a second)", MAX_RANGE_RATE_HZ),
    ("depth", MAX_DEPTH),
    ("iterations", MAX_ITERATIONS),
    ("the exhaustive planner's tree nodes (n + ... + n^depth, n discrete actions)",
     MAX_EXHAUSTIVE_NODES), ("grid points a side", MAX_GRID),
    ("seconds an action (action_length / speed)", MAX_ACTION_S),
    ("terrain nodes (area / resolution^2, height maps, meshes)", MAX_TERRAIN_NODES),
    ("trials or seeds", MAX_TRIALS), ("runs a sweep (cells x planners x trials)", MAX_RUNS),
    ("workers", MAX_WORKERS), ("retries", MAX_RETRIES),
    ("lengths and heights (m)", MAX_LENGTH_M), ("variances (m^2)", MAX_VARIANCE_M2),
    ("kappa", MAX_KAPPA), ("seed", MAX_SEED), ("refit_every", MAX_REFIT_EVERY),
)


def describe_limits() -> str:
    """The limits in one line of text, for --help."""
    return "; ".join(f"{name} <= {value:,}" if isinstance(value, int)
                     else f"{name} <= {value:g}" for name, value in LIMITS)
