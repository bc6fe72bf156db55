"""Ctrl-C: one line, exit status 130, whatever the command was doing.

main() in flight.cli catches KeyboardInterrupt around each command; `quiet_interrupt`
covers what comes before it, the command's imports (numpy, scipy, MuJoCo: seconds on a
loaded machine), where a Ctrl-C used to print the import's whole traceback. The command's
child processes ignore SIGINT from birth (flight.lifeline.sigint_ignored and
ignore_ctrl_c), so theirs print nothing either.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

from flight.exits import EXIT_INTERRUPTED

INTERRUPTED = "bopomdp: interrupted"


@contextlib.contextmanager
def quiet_interrupt() -> Iterator[None]:
    """A KeyboardInterrupt in the block prints INTERRUPTED and exits with status 130."""
    try:
        yield
    except KeyboardInterrupt:
        print(INTERRUPTED, file=sys.stderr)
        raise SystemExit(EXIT_INTERRUPTED) from None
