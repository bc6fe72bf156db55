"""The parts of scipy the planner uses, imported where first used rather than with the
planner: 0.3 s that a command which only reads the planners' names (`bopomdp --help`) need
not pay. `load()` imports them all; a planner and a hyper-parameter learner call it when
made, so that no decision's or refit's timing includes an import."""

from __future__ import annotations


def load() -> None:
    """Import every scipy module the planner imports lazily (once; then a no-op)."""
    import scipy.linalg.blas  # noqa: F401
    import scipy.linalg.lapack  # noqa: F401
    import scipy.ndimage  # noqa: F401
    import scipy.optimize  # noqa: F401
