"""Child processes that die with their parent, even when the parent is SIGKILLed (it runs no
clean-up then): an experiment's pool workers, the MAVLink setpoint worker. Linux only, no
dependency: prctl(2) through ctypes, and the parent's pid.

- `die_with_parent(parent_pid)`, called first thing in a child: the kernel sends the child
  `signum` when its parent dies (PR_SET_PDEATHSIG), and a watchdog thread checks the parent
  pid every CHECK_S seconds too, for what PDEATHSIG misses: it fires when the *thread* that
  started the child exits, so it is only asked for when the parent started the child from
  its main thread (`from_main_thread`), and it does not exist off Linux.
- `parent_gone(parent_pid)`: for a child with a loop of its own (the setpoint worker),
  which must do something first (land the vehicle) rather than be killed.
- `sigint_ignored()` and `ignore_ctrl_c()`: children started in the one, calling the other
  first, ignore Ctrl-C and SIGHUP; the parent handles them, one during the start included
  (held, then delivered).

The rerun recorder needs neither: it reads its parent's pipe, whose end closing is its
parent's death, and it then finishes its file (flight.output.rerun_logger). The resource
tracker of multiprocessing exits once every process holding its pipe (the parent and the
workers) has gone, and unlinks the named semaphores a SIGKILLed parent could not (its
queues'); `start_resource_tracker` starts it without its UserWarning about them, which
otherwise reached the terminal a moment after the kill ("There appear to be 5 leaked
semaphore objects to clean up at shutdown"): cleaning them up is its job, not a fault.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator

PR_SET_PDEATHSIG = 1  # linux/prctl.h
# What a command's children ignore, the command's to handle: Ctrl-C, and a closed
# terminal's SIGHUP (to the whole group too; the command ends as on Ctrl-C, flight.interrupt).
CHILD_IGNORED = (signal.SIGINT, signal.SIGHUP)
CHECK_S = 0.5  # how often the watchdog looks at the parent pid


def parent_gone(parent_pid: int) -> bool:
    """Whether the process that started this one has exited (this one was re-parented)."""
    return os.getppid() != parent_pid


def _pdeathsig(signum: int) -> None:
    """Ask the kernel for `signum` when the parent dies (Linux; nothing elsewhere)."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signum), 0, 0, 0)


def _watch(parent_pid: int, signum: int) -> None:
    while not parent_gone(parent_pid):
        time.sleep(CHECK_S)
    os.kill(os.getpid(), signum)


def die_with_parent(parent_pid: int, from_main_thread: bool = True,
                    signum: int = signal.SIGKILL) -> None:
    """In a child process: receive `signum` (default SIGKILL: nothing to finish) once
    `parent_pid` has exited. from_main_thread: the parent started this process from its
    main thread (then PR_SET_PDEATHSIG is safe: see the module docstring)."""
    if from_main_thread:
        _pdeathsig(signum)
    if parent_gone(parent_pid):  # it died before prctl took effect
        os.kill(os.getpid(), signum)
    threading.Thread(target=_watch, args=(parent_pid, signum), name="lifeline",
                     daemon=True).start()


# A -W filter for the tracker's process alone (it reads PYTHONWARNINGS as it starts): its
# UserWarnings, which are the leaked-resources report at its exit. The message cannot be
# named instead: the filter's fields are split at ':', and the message holds one.
TRACKER_WARNINGS = "ignore::UserWarning:multiprocessing.resource_tracker"


def start_resource_tracker() -> None:
    """Start multiprocessing's resource tracker (if not running) with TRACKER_WARNINGS
    added to PYTHONWARNINGS for its start alone; this process's filters are unchanged."""
    from multiprocessing import resource_tracker

    saved = os.environ.get("PYTHONWARNINGS")
    with environ({"PYTHONWARNINGS": f"{saved},{TRACKER_WARNINGS}" if saved
                  else TRACKER_WARNINGS}), _held(signal.SIGHUP):
        # SIGHUP blocked in the tracker for good (it inherits the mask and unblocks only
        # SIGINT and SIGTERM, which it ignores): a closed terminal's SIGHUP to the group
        # killed it, and the command's relaunched one printed a KeyError traceback for
        # every semaphore the first had registered. Held here, not lost.
        resource_tracker.ensure_running()


@contextlib.contextmanager
def environ(values: dict[str, str]) -> Iterator[None]:
    """os.environ with `values` set for the block, then as it was: the environment the
    child processes started inside it inherit."""
    saved = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@contextlib.contextmanager
def _held(*signums: int) -> Iterator[None]:
    """`signums` blocked in this thread for the block (pending ones delivered after)."""
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, set(signums))
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def started_from_main_thread() -> bool:
    """In the parent: whether this thread is the main one (for die_with_parent)."""
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def sigint_ignored() -> Iterator[None]:
    """Start child processes inside this block, each calling `ignore_ctrl_c()` first thing:
    a Ctrl-C at the terminal, which reaches the whole process group, is then the parent's
    alone to handle, even during the children's start-up.

    The block holds SIGINT blocked and changes nothing else: a Ctrl-C meanwhile stays
    pending in the parent and reaches its own handler when the block ends, so a single
    Ctrl-C always ends the command. The children inherit the mask (fork and exec keep it),
    so a Ctrl-C during their start stays pending in them too, until ignore_ctrl_c() sets
    SIG_IGN, which discards it. The parent must never set SIG_IGN itself, not even blocked:
    POSIX discards a pending signal whose action becomes SIG_IGN, so a Ctrl-C in the
    instant between blocking and ignoring was lost and the command flew on (seen once in
    test_interrupt). multiprocessing's resource tracker unblocks SIGINT after starting
    itself (on the first spawned process), which would end the block early: it is started
    before the block, where its own guard holds a Ctrl-C for the parent's handler. Main
    thread only (a signal mask is per thread; Ctrl-C goes to the main thread's handler);
    elsewhere the block does nothing. A Ctrl-C may also arrive through another thread of
    the parent, which does not block it: Python then runs the handler in the main thread at
    once, inside the block; sooner, and still not lost."""
    start_resource_tracker()
    if not started_from_main_thread():
        yield
        return
    with _held(*CHILD_IGNORED):  # a held Ctrl-C is delivered when the block ends
        yield


def ignore_ctrl_c() -> None:
    """First thing in a child started inside sigint_ignored(): ignore SIGINT and SIGHUP
    (CHILD_IGNORED), which drops one held since the start (the parent handles it). They
    stay blocked, as the child inherited them: ignored either way."""
    for signum in CHILD_IGNORED:
        signal.signal(signum, signal.SIG_IGN)
