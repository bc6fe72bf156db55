"""Ctrl-C: one line, exit status 130, whatever the command was doing; SIGTERM and SIGHUP
(`kill PID`, `timeout`, a service manager's stop, a closed terminal) the same way, with
128 + their number (143, 129).

main() in flight.cli catches KeyboardInterrupt around each command; `quiet_interrupt`
covers what comes before it, the command's imports (numpy and the parser's modules; scipy
and MuJoCo load later, inside the command), where a Ctrl-C used to print the import's whole
traceback. The command's
child processes ignore SIGINT from birth (flight.lifeline.sigint_ignored and
ignore_ctrl_c), so theirs print nothing either.

SIGTERM and SIGHUP used to end a command at once, as SIGKILL does: what was written was
kept, but without a line, a held vehicle or a closed log. `stop_signals_interrupt()`
raises `Terminated`, a KeyboardInterrupt, from them, so every Ctrl-C path (hold the
vehicle, close the logs, say how to resume) runs for them too. A signal already ignored
when the command starts (`nohup` ignores SIGHUP) stays ignored, and only the first one
raises: the clean-up it starts is not cut short by a second.

`deferred()` holds all three back while a child process is being started: raised inside
`subprocess.Popen`, they lost the handle of a child already running, which then outlived
the command (`view --screenshot`'s browser, SIGTERMed as it started, in 4 of 7 tries).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator

from flight.exits import EXIT_INTERRUPTED

INTERRUPTED = "bopomdp: interrupted"
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class Terminated(KeyboardInterrupt):
    """A stop signal (SIGTERM, SIGHUP), ended as a Ctrl-C is."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum

    @property
    def line(self) -> str:
        return f"bopomdp: stopped by {signal.Signals(self.signum).name}"

    @property
    def status(self) -> int:
        return 128 + self.signum  # what a shell reports for a process the signal killed


@contextlib.contextmanager
def stop_signals_interrupt() -> Iterator[None]:
    """In the block, SIGTERM and SIGHUP raise Terminated in the main thread (the first one;
    later ones are ignored while the command ends); then the handlers are as they were.
    Elsewhere than the main thread the block does nothing (Python's handlers run there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    raised = _RECEIVED
    raised.clear()

    def handler(signum, _frame) -> None:
        if not raised:
            raised.append(signum)
            raise Terminated(signum)

    with _handled(STOP_SIGNALS, handler) as saved:
        _ACTIVE.append((handler, tuple(saved)))
        try:
            yield
        finally:
            _ACTIVE.pop()


DEFERRABLE = (signal.SIGINT, *STOP_SIGNALS)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """In the block, Ctrl-C, SIGTERM and SIGHUP are recorded, not acted on; at its end the
    handlers are as they were and the first one recorded is handed to its own (Ctrl-C's
    KeyboardInterrupt, stop_signals_interrupt's Terminated, or the default action). Start a
    child inside it and assign its handle there, inside the `try` whose `finally` stops it:
    the signal then comes where the child can be stopped.

    Swapping the handlers, unlike blocking the signals (flight.lifeline.sigint_ignored),
    also holds back a signal that reaches another thread: Python runs its handler in the
    main thread whichever thread the kernel chose. Ignored signals stay ignored; main
    thread only (elsewhere the block does nothing: handlers cannot be set there)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []

    def record(signum, _frame) -> None:
        received.append(signum)

    with _handled(DEFERRABLE, record) as saved:
        yield
    if received:
        signum, old = received[0], saved[received[0]]
        if callable(old):
            old(signum, None)
        else:  # SIG_DFL (or a handler set outside Python): what the signal would have done
            signal.raise_signal(signum)


@contextlib.contextmanager
def _handled(signums: tuple[int, ...], handler) -> Iterator[dict]:
    """`handler` for each of `signums` that is not ignored, for the block (yields {signal:
    the handler it replaced}); then each as it was (SIG_DFL for one set outside Python)."""
    saved = {}
    try:
        for signum in signums:
            if signal.getsignal(signum) is not signal.SIG_IGN:
                saved[signum] = signal.signal(signum, handler)
        yield saved
    finally:
        for signum, old in saved.items():
            signal.signal(signum, old if old is not None else signal.SIG_DFL)


_ACTIVE: list = []  # (handler, its signals) of the stop_signals_interrupt blocks open
_RECEIVED: list[int] = []  # the stop signal the last block raised Terminated for


def as_stop_signal(exc: KeyboardInterrupt) -> Terminated | None:
    """The Terminated a KeyboardInterrupt stands for, or None for a Ctrl-C: Ray's C++ wait
    turns any exception a signal handler raises into a plain KeyboardInterrupt (a SIGHUP
    to an experiment on Ray said "bopomdp: interrupted", status 130)."""
    if isinstance(exc, Terminated):
        return exc
    return Terminated(_RECEIVED[0]) if _RECEIVED else None


def reclaim_stop_signals() -> None:
    """Install the open stop_signals_interrupt block's handler again, after a library set
    its own: ray.init makes SIGTERM a bare sys.exit(15) (and Ray's C++ core printed six
    lines of "*** SIGTERM received ..."), no line, no resume hint."""
    if _ACTIVE and threading.current_thread() is threading.main_thread():
        handler, signums = _ACTIVE[-1]
        for signum in signums:
            signal.signal(signum, handler)


@contextlib.contextmanager
def quiet_interrupt() -> Iterator[None]:
    """A KeyboardInterrupt in the block prints INTERRUPTED and exits with status 130."""
    try:
        yield
    except KeyboardInterrupt:
        print(INTERRUPTED, file=sys.stderr)
        raise SystemExit(EXIT_INTERRUPTED) from None
