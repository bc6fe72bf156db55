"""Where an experiment's (planner, trial) runs, or the fault campaign's flights, execute: a
local process pool or Ray.

Both executors offer the same three calls, used by the driver loop (flight.experiments.run)
and by `run_tasks`:

- `submit(task) -> handle`: start one task (a picklable object whose `run()` is a pure
  function call: a `Job`, or a campaign case), run by `execute_task(task)`;
- `wait(handles) -> [(handle, result, error)]`: block until at least one has finished and
  return every finished one, with its TrialResult or the exception it raised (a lost worker
  surfaces here as an exception too: BrokenProcessPool locally, WorkerCrashedError /
  NodeDiedError on Ray);
- `cancel()`: drop whatever has not finished (Ctrl-C, a failed driver).

Results do not depend on the executor: a job is a pure function of its arguments (its
random streams come from SeedSequence([seed, trial, planner_index]), flight.mission.streams),
and
every worker runs with one BLAS thread, so the floating-point reductions are the same
everywhere and the files are identical bit for bit.

Failure injection (for tests of retries, documented here because it is the only test hook):
the environment variable BOPOMDP_FAIL_TRIAL="PLANNER:TRIAL[:TIMES[:crash]][,...]" makes the
given (planner, trial) of every cell raise InjectedFailure on its first TIMES attempts
(default: every attempt), or with ":crash" kill its worker process instead (os._exit, a
lost worker). The driver reads it once, when a run starts, and passes it to the job, so it
reaches local and Ray workers alike.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor
from concurrent.futures import wait as futures_wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from multiprocessing import active_children, get_context
from typing import Any, Protocol

from flight.config import ConfigError, integer, one_of, optional, setting, validate
from flight.experiments.config import EXECUTORS, ExperimentConfig
from flight.experiments.trial import TrialResult, run_trial
from flight.interrupt import reclaim_stop_signals
from flight.lifeline import (
    die_with_parent,
    environ,
    ignore_ctrl_c,
    sigint_ignored,
    start_resource_tracker,
    started_from_main_thread,
)
from flight.limits import MAX_RETRIES, MAX_WORKERS
from flight.reaper import Reaper

FAIL_ENV = "BOPOMDP_FAIL_TRIAL"
# One BLAS/OpenMP thread per worker: no oversubscription, identical reductions everywhere.
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
WORKER_STOP_S = 10.0  # what a terminated worker gets to exit


class InjectedFailure(RuntimeError):
    """The failure BOPOMDP_FAIL_TRIAL asks for (tests of retries only)."""


@dataclass(frozen=True)
class RunOptions:
    """How a run executes; none of it changes the results.

    executor: "local" (a spawned process pool, the default) or "ray".
    address: Ray only: None to start a private local Ray, "auto" for the cluster this
        machine belongs to (`ray start`), or "ray://HOST:PORT" for a Ray client.
    workers: concurrent runs (> 0); None for every core (local) or every CPU of the Ray
        cluster.
    retries: further attempts of a failing (planner, trial) before it is reported (>= 0).
    """

    executor: str = setting("local", one_of(EXECUTORS, "executor"))
    address: str | None = None
    workers: int | None = setting(None, optional(integer(1, high=MAX_WORKERS)))
    retries: int = setting(2, integer(0, high=MAX_RETRIES))

    def __post_init__(self) -> None:
        validate(self)
        if self.address is not None:
            if self.executor != "ray":
                raise ConfigError("--address needs --executor ray")
            if not isinstance(self.address, str) or not self.address.strip():
                raise ConfigError(f"bad Ray address {self.address!r}: use auto or "
                                  f"ray://HOST:PORT")


class Task(Protocol):
    """What an executor runs: a picklable object whose run() is a pure function call."""

    def run(self) -> Any: ...


@dataclass(frozen=True)
class Job:
    """One (cell, planner, trial) run.

    cell: the sweep cell's name ("" for a single experiment). attempt: 1 for the first try.
    fail_attempts: attempts <= this fail (0: never; tests only), by InjectedFailure or, with
    crash, by the worker process dying.
    """

    cell: str
    config: ExperimentConfig
    planner: str
    trial: int
    attempt: int = 1
    fail_attempts: int = 0
    crash: bool = False

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.cell, self.planner, self.trial)

    def run(self) -> TrialResult:
        """flight.experiments.trial.run_trial, or the injected failure."""
        if self.attempt <= self.fail_attempts:
            if self.crash:
                os._exit(70)  # a lost worker: no exception, no clean-up
            raise InjectedFailure(f"injected failure of {self.planner} trial {self.trial} "
                                  f"(attempt {self.attempt}, {FAIL_ENV})")
        return run_trial(self.config, self.planner, self.trial)

    def retry(self) -> Job:
        """The same job, one attempt later."""
        return replace(self, attempt=self.attempt + 1)


def parse_fail_env(value: str | None) -> dict[tuple[str, int], tuple[int, bool]]:
    """BOPOMDP_FAIL_TRIAL's value -> {(planner, trial): (failing attempts, crash?)}."""
    out: dict[tuple[str, int], tuple[int, bool]] = {}
    for part in (value or "").split(","):
        if not part.strip():
            continue
        bits = part.strip().split(":")
        try:
            if len(bits) not in (2, 3, 4) or (len(bits) == 4 and bits[3] != "crash"):
                raise ValueError
            times = int(bits[2]) if len(bits) >= 3 else 1 << 30  # 2^30: every attempt
            out[(bits[0], int(bits[1]))] = (times, len(bits) == 4)
        except ValueError:
            raise ConfigError(f"{FAIL_ENV}: expected PLANNER:TRIAL[:TIMES[:crash]], got "
                              f"{part!r}") from None
    return out


def limit_threads() -> None:
    """One BLAS thread in this process (threadpoolctl; THREAD_ENV covers its absence)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=1)


def init_worker(parent_pid: int, from_main_thread: bool) -> None:
    """A pool worker's start: ignore Ctrl-C (the driver's), die with the driver
    (flight.lifeline: a SIGKILLed driver leaves no worker behind), one BLAS thread."""
    ignore_ctrl_c()
    die_with_parent(parent_pid, from_main_thread)
    limit_threads()


def execute_task(task: Task) -> Any:
    """Run one task in a worker, with one BLAS thread."""
    limit_threads()
    return task.run()


def warm_worker(config: ExperimentConfig | None) -> int:
    """Warm a worker up (benchmarks): import the experiment code and, given a config, fly a
    one-step trial of it (builds and caches its terrain, imports what a trial imports).
    Lasts at least 0.5 s so that concurrent warm-ups land on distinct workers."""
    t0 = time.perf_counter()
    limit_threads()
    if config is not None:
        run_trial(replace(config, mission=replace(config.mission, steps=1)), "random", 0)
    time.sleep(max(0.0, 0.5 - (time.perf_counter() - t0)))
    return os.getpid()


# --- local process pool ------------------------------------------------------------------------
class LocalExecutor:
    """A spawned process pool on this machine; a broken pool (a worker killed) is rebuilt
    for the next submission, and the runs in flight come back from `wait` as errors. Its
    workers die with this process (init_worker)."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers if workers is not None else (os.cpu_count() or 1)
        # At most `workers` jobs in the pool, so a worker lost breaks only the runs in flight
        # (a broken pool fails every job it holds).
        self.capacity: int | None = self.workers
        self._pool: ProcessPoolExecutor | None = None
        self._broken = False  # a worker died: the pool fails every job, make a new one
        self._workers: set = set()  # the pool's worker processes (multiprocessing.Process)
        self._env = contextlib.ExitStack()

    def __enter__(self) -> LocalExecutor:
        # Spawned workers inherit the environment at start: one BLAS thread each.
        self._env.enter_context(environ(THREAD_ENV))
        return self

    def __exit__(self, *exc: Any) -> None:
        if exc[0] is not None:
            self.cancel()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        self._env.close()

    def _live_pool(self) -> ProcessPoolExecutor:
        if self._pool is not None and self._broken:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
            self._workers = {p for p in self._workers if p.is_alive()}
        self._broken = False
        if self._pool is None:
            start_resource_tracker()  # before the pool's queues start it (warm_up)
            self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                             mp_context=get_context("spawn"),
                                             initializer=init_worker,
                                             initargs=(os.getpid(),
                                                       started_from_main_thread()))
        return self._pool

    def submit(self, task: Task) -> Future:
        # A submission may start a worker (the pool starts them as the first `workers` jobs
        # come): those are made with Ctrl-C ignored (flight.lifeline.sigint_ignored), and
        # the processes they start are kept, for cancel().
        starts = self._pool is None or self._broken or len(self._workers) < self.workers
        before = set(active_children()) if starts else set()
        with sigint_ignored() if starts else contextlib.nullcontext():
            try:
                return self._live_pool().submit(execute_task, task)
            except BrokenProcessPool:  # broke between the check and the submission
                self._broken = True
                return self._live_pool().submit(execute_task, task)
            finally:
                if starts:
                    self._workers |= set(active_children()) - before

    def wait(self, handles: Sequence[Future]) -> list[tuple[Future, Any, BaseException | None]]:
        done, _ = futures_wait(handles, return_when=FIRST_COMPLETED)
        out = []
        for f in handles:
            if f in done:
                exc = f.exception()
                if isinstance(exc, BrokenProcessPool):
                    self._broken = True
                out.append((f, None if exc else f.result(), exc))
        return out

    def warm_up(self, config: ExperimentConfig | None = None) -> list[int]:
        """Start every worker and warm it up with `config` (warm_worker; so timing excludes it);
        returns the worker process ids."""
        pool = self._live_pool()
        return sorted(set(pool.map(warm_worker, [config] * self.workers)))

    def cancel(self) -> None:
        """Drop the queued runs and stop the running ones: the workers ignore Ctrl-C (the
        driver's to handle) and would otherwise finish their runs before the pool exits."""
        if self._pool is None:
            return
        pool, self._pool = self._pool, None
        workers, self._workers = self._workers, set()
        # The pool's manager thread closes its wakeup pipe as it ends; interpreter exit
        # writes to that pipe without the lock it is closed under (CPython 3.11's
        # concurrent.futures _python_exit), and raced with the close it printed an
        # "Exception ignored ... Bad file descriptor" traceback after an interrupted
        # experiment. So the thread is let end below; shutdown() forgets it, so take it now.
        manager = pool._executor_manager_thread  # None before the first submit
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in workers:
            proc.terminate()
        for proc in workers:
            proc.join(WORKER_STOP_S)
        if manager is not None:
            manager.join(WORKER_STOP_S)


# --- Ray ---------------------------------------------------------------------------------------
class RayExecutor:
    """One Ray task per job (num_cpus=1). Joins the Ray session this process already has,
    else connects to `address` (auto, ray://HOST:PORT) or starts a private local Ray with
    `workers` CPUs; shuts Ray down on exit only if it started it. With `workers` set, at
    most that many jobs are in flight. A private Ray's processes die with this driver,
    SIGKILLed or not (flight.reaper); a cluster's are the cluster's."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        self.address = address
        self.requested_workers = workers
        self.workers = workers or 0
        self.capacity = workers
        self._ray: Any = None
        self._remote: Any = None
        self._started = False
        self._refs: list[Any] = []
        self._reaper: contextlib.ExitStack | None = None

    def __enter__(self) -> RayExecutor:
        try:
            import ray
        except ImportError as exc:
            raise ConfigError(f"--executor ray needs Ray ({exc}): pip install "
                              f"'bopomdp-twin[cluster]'") from None
        import logging

        self._ray = ray
        if not ray.is_initialized():
            _check_reachable(self.address)
            kwargs: dict[str, Any] = dict(include_dashboard=False, logging_level=logging.WARNING,
                                          log_to_driver=False,
                                          runtime_env={"env_vars": dict(THREAD_ENV)})
            if self.address is None:
                kwargs["num_cpus"] = self.requested_workers or (os.cpu_count() or 1)
            try:
                if self.address is not None and self.address.startswith("ray://"):
                    kwargs.pop("include_dashboard")  # not a client option
                self._init(kwargs)
            except ImportError as exc:  # ray:// needs the client extra (grpcio)
                raise ConfigError(f"cannot connect to Ray at {self.address}: {exc} (Ray "
                                  f"client addresses need: pip install 'ray[client]')"
                                  ) from None
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise ConfigError(f"cannot connect to Ray at {self.address or 'local'}: "
                                  f"{' '.join(str(exc).split())}") from None
            self._started = True
            reclaim_stop_signals()  # ray.init took SIGTERM
        if not self.workers:
            self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        # max_retries=0: the driver retries (uniformly for task errors and lost workers).
        self._remote = ray.remote(num_cpus=1, max_retries=0)(execute_task).options(
            runtime_env={"env_vars": dict(THREAD_ENV)})
        return self

    def _init(self, kwargs: dict[str, Any]) -> None:
        """ray.init; a private Ray (no address) is started marked for a Reaper, so that
        its processes die with this driver even when it is SIGKILLed (flight.reaper)."""
        if self.address is not None:
            self._ray.init(address=self.address, **kwargs)
            return
        with contextlib.ExitStack() as armed:  # disarmed again if ray.init fails
            reaper = armed.enter_context(Reaper())
            with environ(reaper.mark):  # Ray's processes inherit it as they start
                self._ray.init(**kwargs)
            self._reaper = armed.pop_all()  # Ray is up: __exit__ disarms it once Ray is down

    def __exit__(self, *exc: Any) -> None:
        self.cancel()
        if self._started:
            self._ray.shutdown()
            self._started = False
        if self._reaper is not None:
            self._reaper.close()  # Ray is down: disarm it
            self._reaper = None

    def submit(self, task: Task) -> Any:
        ref = self._remote.remote(task)
        self._refs.append(ref)
        return ref

    def wait(self, handles: Sequence[Any]) -> list[tuple[Any, Any, BaseException | None]]:
        ray = self._ray
        done, _ = ray.wait(list(handles), num_returns=1)
        ready, _ = ray.wait(list(handles), num_returns=len(handles), timeout=0)
        out = []
        for ref in {r.hex(): r for r in [*done, *ready]}.values():
            try:
                out.append((ref, ray.get(ref), None))
            except Exception as exc:  # noqa: BLE001 (RayTaskError, WorkerCrashedError, ...)
                out.append((ref, None, exc))
        finished = {r.hex() for r, _, _ in out}
        self._refs = [r for r in self._refs if r.hex() not in finished]
        return out

    def warm_up(self, config: ExperimentConfig | None = None) -> list[int]:
        """Start `workers` worker processes and warm each up with `config` (warm_worker); returns
        their process ids (on this machine for a local Ray)."""
        warm = self._ray.remote(num_cpus=1)(warm_worker).options(
            runtime_env={"env_vars": dict(THREAD_ENV)})
        pids: set[int] = set()
        for _ in range(10):  # a worker that starts late lets another take its warm-up: again
            pids |= set(self._ray.get([warm.remote(config) for _ in range(self.workers)]))
            if len(pids) >= self.workers:
                break
        return sorted(pids)

    def cancel(self) -> None:
        if self._ray is None:
            return
        for ref in self._refs:
            try:
                self._ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 (already finished or gone)
                pass
        self._refs = []


def _check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """ConfigError unless HOST:PORT (or ray://HOST:PORT) accepts a TCP connection within
    timeout_s seconds: ray.init would otherwise retry an unreachable head for minutes."""
    if address is None or address == "auto":
        return
    import socket

    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"bad Ray address {address!r}: use auto, HOST:PORT or "
                          f"ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ConfigError(f"cannot reach Ray at {address}: {exc.strerror or exc}") from None


def make_executor(options: RunOptions) -> LocalExecutor | RayExecutor:
    """The executor `options` name (use it as a context manager)."""
    if options.executor == "ray":
        return RayExecutor(options.address, options.workers)
    return LocalExecutor(options.workers)


def error_message(exc: BaseException) -> str:
    """One line naming the original exception (Ray wraps task errors in RayTaskError)."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def run_tasks(options: RunOptions, tasks: Sequence[Task],
              on_done: Callable[[int, Any], None] | None = None) -> list[Any]:
    """Run every task on the executor `options` names, at most its capacity at a time;
    returns their results in the order given. on_done(index, result) as each finishes. The
    first task that fails stops the rest and its error is raised."""
    results: list[Any] = [None] * len(tasks)
    with make_executor(options) as executor:
        pending = list(range(len(tasks)))
        inflight: dict[Any, int] = {}
        try:
            while pending or inflight:
                while pending and (executor.capacity is None
                                   or len(inflight) < executor.capacity):
                    i = pending.pop(0)
                    inflight[executor.submit(tasks[i])] = i
                for handle, result, exc in executor.wait(list(inflight)):
                    i = inflight.pop(handle)
                    if exc is not None:
                        raise exc
                    results[i] = result
                    if on_done is not None:
                        on_done(i, result)
        except BaseException:
            executor.cancel()
            raise
    return results

