"""flight.lifeline.sigint_ignored: the parent's Ctrl-C is held, never dropped, while children
start; the children ignore it. Real signals to real processes."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading

from flight.lifeline import ignore_ctrl_c, sigint_ignored


def _report_disposition(ready, go) -> None:
    """A child: ignore Ctrl-C as the product's children do, then unblock SIGINT (as a library
    in it may: multiprocessing's resource tracker does), say so, wait for the parent's word:
    neither the Ctrl-C held since its start nor one sent now may end this process."""
    ignore_ctrl_c()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
    ready.send(signal.getsignal(signal.SIGINT) == signal.SIG_IGN)
    go.recv()


def test_the_parent_never_ignores_sigint_while_children_start():
    # POSIX discards a *pending* signal whose action becomes SIG_IGN, even a blocked one:
    # a parent that ignores SIGINT for the block can lose a Ctrl-C that arrives as the
    # block begins. The guarantee is that its own handler stays installed throughout.
    handler = signal.getsignal(signal.SIGINT)
    with sigint_ignored():
        assert signal.getsignal(signal.SIGINT) is handler
        assert signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, [])
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])


def test_a_ctrl_c_during_the_block_reaches_the_parent_at_its_end():
    seen: list[str] = []
    previous = signal.signal(signal.SIGINT, lambda *_: seen.append("ctrl-c"))
    try:
        with sigint_ignored():
            # To the main thread, whose mask the block sets: a signal to the process goes to
            # any thread not blocking it (another thread of the full suite took one, and
            # Python then ran the handler inside the block, which is prompt, not lost).
            signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
            seen.append("block went on")
        # The handler has run once the mask is restored (Python runs it at the next
        # bytecode boundary, before this line).
        assert seen == ["block went on", "ctrl-c"]
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_child_started_in_the_block_ignores_a_ctrl_c_sent_at_once():
    ctx = mp.get_context("spawn")
    ready_in, ready_out = ctx.Pipe(duplex=False)
    go_in, go_out = ctx.Pipe(duplex=False)
    seen: list[str] = []
    previous = signal.signal(signal.SIGINT, lambda *_: seen.append("ctrl-c"))
    try:
        with sigint_ignored():
            child = ctx.Process(target=_report_disposition, args=(ready_out, go_in))
            child.start()
            # Straight after the start, before the child has run any of its own code: the
            # Ctrl-C a terminal sends to the whole group, which the child must survive.
            os.kill(child.pid, signal.SIGINT)
        ready_out.close()  # the child's ends alone: a child that died is EOF, not a hang
        go_in.close()
        assert ready_in.poll(None) and ready_in.recv() is True
        os.kill(child.pid, signal.SIGINT)  # and once it runs
        go_out.send(None)
        child.join()
        assert child.exitcode == 0  # a KeyboardInterrupt would have made it 1
        assert seen == []  # nothing was sent to the parent
    finally:
        signal.signal(signal.SIGINT, previous)
