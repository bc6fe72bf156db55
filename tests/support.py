"""Helpers several test modules share (not tests themselves)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight.mission.streams import terrain_stream
from twin.models.terrain_gen import make_terrain
from twin.sitl.server import stop_vehicle
from twin.sitl.vehicle import SitlVehicle


def stop_flights_after(monkeypatch, steps: int) -> None:
    """Make `bopomdp fly --time-limit S` (any S) stop once `steps` steps are finished, as
    its time limit would (hold, land, summary.json with status time_limit, exit 0), at that
    step whatever the wall clock: a flight interrupted at a step boundary, then resumed."""
    from flight.commands import fly
    from flight.mission.guard import MissionGuard

    class AfterSteps(MissionGuard):
        def should_stop(self, step: int, elapsed_s: float) -> str | None:
            if step > steps:
                self.stop_reason = f"stopped after {steps} steps"
            return self.stop_reason

    monkeypatch.setattr(fly, "MissionGuard", AfterSteps)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ByteSink:
    """A pymavlink output file that keeps what is written."""

    def __init__(self) -> None:
        self.data = b""

    def write(self, b: bytes) -> None:
        self.data += b


def sitl_vehicle_on_a_sink() -> tuple[SitlVehicle, mavlink.MAVLink, ByteSink]:
    """The twin's MAVLink vehicle over hills (seed 0) standing at the origin, its telemetry
    into a ByteSink, and a ground station's MAVLink encoder: (vehicle, gcs, sink)."""
    sink = ByteSink()
    v = SitlVehicle(make_terrain("hills", terrain_stream(0)), np.random.default_rng(0),
                    mavlink.MAVLink(sink, srcSystem=1, srcComponent=1), speed=1.0,
                    start_xy=(0.0, 0.0), loss_land_s=2.0)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    return v, gcs, sink


@contextlib.contextmanager
def sitl_process(*args: str) -> Iterator[int]:
    """`bopomdp sitl` with `args` on a free UDP port, in a subprocess; yields the port once
    the vehicle listens (its first output line says so: no wall-clock guess of its start-up
    on a loaded machine), and stops it (SIGTERM, checked) at the end of the block."""
    with sitl_vehicle(*args) as (port, _):
        yield port


@contextlib.contextmanager
def sitl_vehicle(*args: str) -> Iterator[tuple[int, subprocess.Popen]]:
    """sitl_process's vehicle, yielded with its process (port, Popen): for a test that must
    tell a dead vehicle from a quiet one."""
    port = free_udp_port()
    proc = subprocess.Popen([sys.executable, "-m", "flight.cli", "sitl", "--port", str(port),
                             *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("sitl: "), f"the sitl did not start: {line}{proc.stdout.read()}"
        yield port, proc
    finally:
        stopped = stop_vehicle(proc)
        proc.stdout.close()
    assert stopped, "the sitl vehicle ignored SIGTERM (killed)"


@contextlib.contextmanager
def sitl_with_stats(tmp_path: Path, *extra: str) -> Iterator[tuple[str, Path]]:
    """A sitl vehicle at 5x real time at (0, 0) on a free port; yields (link spec, stats
    path) once it listens (its first output line says so: its start-up, seconds on a loaded
    machine, is not the vehicle's silence). The stats JSON is written when it is stopped
    (SIGTERM, checked) at the end of the block."""
    port = free_udp_port()
    stats = tmp_path / f"sitl-{port}.json"
    proc = subprocess.Popen([sys.executable, "-m", "flight.cli", "sitl", "--port", str(port),
                             "--speed", "5", "--start", "0,0", "--stats", str(stats), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("sitl: "), f"the sitl did not start: {line}"
        yield f"mavlink://127.0.0.1:{port}", stats
    finally:
        stopped = stop_vehicle(proc)
        proc.stdout.close()
    assert stopped, "the sitl ignored SIGTERM (killed)"


# `bopomdp` in a child process under resource limits: a file-size cap stands in for a full
# disk (SIGXFSZ ignored, so a write past it fails with EFBIG as on a full disk, instead of
# killing the process), an address-space cap for a small machine.
LIMITED_BOPOMDP = """
import resource, signal, sys
file_size, address_space = (int(v) for v in sys.argv[1:3])
if file_size > 0:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (file_size, file_size))
if address_space > 0:
    resource.setrlimit(resource.RLIMIT_AS, (address_space, address_space))
from flight.cli import main
sys.exit(main(sys.argv[3:]))
"""


def limited_bopomdp(args: list[str], file_size: int = 0, address_space: int = 0,
                    timeout: float = 600.0) -> subprocess.CompletedProcess:
    """Run `bopomdp ARGS` in a child whose files may not grow past `file_size` bytes and
    whose address space may not pass `address_space` bytes (0: no limit); the limits pass
    to its own children (the recorder). timeout: a guard against a hang, not a measure."""
    return subprocess.run([sys.executable, "-c", LIMITED_BOPOMDP, str(file_size),
                           str(address_space), *args], capture_output=True, text=True,
                          timeout=timeout, check=False)


def small_mission(folder, **keys) -> str:
    """A mission TOML (iterations 10, depth 1: a quick flight) in `folder`; its path."""
    path = folder / "small.toml"
    lines = {"iterations": 10, "depth": 1, **keys}
    path.write_text("".join(f"{k} = {v!r}\n" for k, v in lines.items()))
    return str(path)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def descendants(pid: int) -> set[int]:
    """Every live process below `pid` (children, theirs, ...), read from /proc."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                stat = fh.read()
        except OSError:  # it exited meanwhile
            continue
        parents[int(entry)] = int(stat.rpartition(")")[2].split()[1])  # field 4: ppid
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier}
        found |= frontier
    return found


def alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False


ROOT = Path(__file__).resolve().parents[1]


def csv_rows(path: Path) -> int:
    """The data rows of a CSV log (its lines but the header; 0 while it does not exist)."""
    try:
        with path.open() as fh:
            return sum(1 for _ in fh) - 1
    except FileNotFoundError:
        return 0


def json_lines(path: Path) -> int:
    """The finished records of a JSON-lines log (its complete lines; 0 while it does not
    exist)."""
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


SHM = Path("/dev/shm")


def mapped_semaphores(pids: set[int]) -> set[Path]:
    """The named semaphores (/dev/shm/sem.mp-*: multiprocessing's queue locks under spawn)
    the processes `pids` have mapped, read from /proc/PID/maps."""
    found = set()
    for pid in pids:
        try:
            with open(f"/proc/{pid}/maps") as fh:
                maps = fh.read()
        except OSError:  # it exited meanwhile
            continue
        found |= {Path(word) for word in maps.split()
                  if word.startswith(f"{SHM}/sem.mp-")}
    return found


def sigkill_when_logged(argv: list[str], log: Path, rows: int,
                        count: Callable[[Path], int] = csv_rows) -> set[Path]:
    """Run `bopomdp ARGV` in a child and SIGKILL it once `log` holds `rows` records by
    `count` (CSV data rows unless told; the event: the logged record, or the child's exit,
    which fails: no wall-clock bound). Fails unless the child died
    of the SIGKILL, not of finishing first. The child has a session of its own and the
    SIGKILL goes to all of it at once (the command and the workers it started, as a crash of
    the machine takes them): a worker that outlived its driver for a moment (its lifeline
    checks every CHECK_S when PR_SET_PDEATHSIG cannot serve) could otherwise log further
    rows after the event, the flight the kill was to cut short finished (tests/test_orphans.py
    checks that workers die with their driver).

    The group's SIGKILL takes multiprocessing's resource tracker too, which would have
    unlinked the pool's named semaphores: they stayed in /dev/shm (189 files after some
    suites). So the group is stopped (SIGSTOP: at once, as the kill would) and the
    semaphores its processes have mapped read before the kill, and removed after it, those
    alone (other programs' are not touched); returns them."""
    proc = subprocess.Popen([sys.executable, "-m", "flight.cli", *argv], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        while count(log) < rows:
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.005)
        os.killpg(proc.pid, signal.SIGSTOP)  # frozen at the event, as the kill would
        semaphores = mapped_semaphores({proc.pid} | descendants(proc.pid))  # (slow: /proc)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        for path in semaphores:
            path.unlink(missing_ok=True)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL  # killed, not finished
    return semaphores


def concurrently(*calls: Callable[[], object]) -> list:
    """Run independent calls that each wait on a child process of their own at once, in
    threads, so that the children share the machine's cores instead of taking turns (a
    child is one busy core at most). Their results in order; an exception is re-raised."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(calls)) as pool:
        futures = [pool.submit(call) for call in calls]
        return [future.result() for future in futures]


def beside_children(here: Callable[[], object], *children: Callable[[], object]) -> tuple:
    """Call `here` in this thread (an in-process `main` installs signal handlers, which only
    the main thread may) while `children`, each waiting on a child process of its own, run
    in threads: (here's result, [the children's results]); an exception is re-raised."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(children)) as pool:
        futures = [pool.submit(child) for child in children]
        result = here()
        return result, [future.result() for future in futures]
