"""Processes that die with this one though they are not its children to the end: a private
Ray's (its GCS, raylet, agents and workers). A SIGKILLed driver takes the GCS and the raylet
with it (Ray's own fate sharing), and its task workers within seconds, but the raylet's
dashboard and runtime-env agents then try to tell the dead GCS, for 60 s, before they exit
(measured with Ray 2.61: alive over a minute after the driver's SIGKILL). Re-parented to
init once the raylet is gone, no process tree finds them then.

So a reaper, a small child of the driver started before Ray, holds the read end of a pipe
from the driver. The pipe's end is the event: the driver closes it after shutting Ray down
(having written DISARM: the reaper exits and touches nothing), or the kernel closes it when
the driver dies, however it dies. Meanwhile the reaper notes the driver's descendants every
0.5 s (pid and start time, so a reused pid is not taken); on the driver's death it SIGKILLs
those still alive and every process whose environment bears this driver's mark (`ENV`, a
token: Ray's processes inherit it, so a worker started in the last half second is found
too; the agents overwrite their environment with their process title, hence the notes),
until none is left, and exits. Linux only (/proc); elsewhere it starts nothing.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import subprocess
import sys

from flight.lifeline import sigint_ignored

ENV = "BOPOMDP_REAPER_TOKEN"
DISARM = b"disarm\n"

# The reaper: stdlib only, so it starts in milliseconds. It ignores Ctrl-C first thing, as
# flight.lifeline.ignore_ctrl_c does (the driver's to handle: a Ctrl-C'd driver shuts Ray
# down and disarms it).
REAPER = r"""
import os, select, signal, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
mark = b"\0BOPOMDP_REAPER_TOKEN=" + os.environ["BOPOMDP_REAPER_TOKEN"].encode() + b"\0"
driver, me = os.getppid(), os.getpid()
def processes():
    # {pid: (ppid, start time)} of every process, from /proc/PID/stat (fields 4 and 22)
    out = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/stat", "rb") as fh:
                fields = fh.read().rpartition(b")")[2].split()
            out[int(pid)] = (int(fields[1]), fields[19])
        except (OSError, IndexError, ValueError):
            pass
    return out
def below(table, root):
    found, frontier = {}, {root}
    while frontier:
        frontier = {p for p, (pp, _) in table.items() if pp in frontier and p not in found}
        found.update({p: table[p][1] for p in frontier})
    return found
def marked(table):
    for pid in table:
        try:
            with open(f"/proc/{pid}/environ", "rb") as fh:
                if mark in b"\0" + fh.read() + b"\0":
                    yield pid
        except OSError:
            pass
seen, told = {}, b""
while True:  # until the driver closes the pipe, or dies; meanwhile note what it started
    ready, _, _ = select.select([sys.stdin.buffer], [], [], 0.5)
    if ready:
        chunk = os.read(sys.stdin.fileno(), 64)
        if not chunk:
            break
        told += chunk
    else:
        seen.update(below(processes(), driver))
if told == b"disarm\n":
    sys.exit(0)
for _ in range(50):  # a process being started meanwhile is found on a later pass
    table = processes()
    found = {p for p, start in seen.items() if p in table and table[p][1] == start}
    found |= set(marked(table))
    found.discard(me)
    if not found:
        break
    for pid in found:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    time.sleep(0.1)
"""


class Reaper:
    """Use as a context manager around starting and stopping the processes to reap: inside
    it, `environ` is the environment those processes must be started with (os.environ plus
    the token: pass it, or put it in os.environ while they start). Leaving the block
    disarms the reaper; a driver that dies inside it has them killed."""

    def __init__(self) -> None:
        self.token = f"{os.getpid()}-{secrets.token_hex(8)}"
        self._proc: subprocess.Popen | None = None

    @property
    def mark(self) -> dict[str, str]:
        return {ENV: self.token}

    def __enter__(self) -> Reaper:
        if not sys.platform.startswith("linux"):
            return self
        with sigint_ignored():
            self._proc = subprocess.Popen([sys.executable, "-c", REAPER],
                                          stdin=subprocess.PIPE,
                                          env={**os.environ, **self.mark},
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return self

    def __exit__(self, *exc) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(OSError):
            proc.stdin.write(DISARM)
        with contextlib.suppress(OSError):
            proc.stdin.close()
        proc.wait()
