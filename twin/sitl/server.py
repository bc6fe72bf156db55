"""The twin's MAVLink vehicle on a UDP port (`bopomdp sitl`), and stopping one that runs in a
subprocess."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from twin.models.terrain_gen import Terrain
from twin.sitl.autopilot import PX4, Autopilot
from twin.sitl.link_faults import LinkFaults
from twin.sitl.vehicle import SitlStats, SitlVehicle
from vehicle.mavlink import open_connection

RECEIVE_BATCH = 200  # messages taken per loop at most, so the physics keeps its pace
MAX_SLEEP_S = 0.005


def serve(terrain: Terrain, port: int, host: str = "127.0.0.1", speed: float = 1.0,
          signing_key: bytes | None = None, start_xy: tuple[float, float] | None = None,
          seed: int = 0, duration: float | None = None, stats_path: Path | None = None,
          ready: Callable[[], None] | None = None,
          faults: LinkFaults | None = None, autopilot: Autopilot = PX4,
          params: dict[str, float] | None = None) -> SitlStats:
    """Run the vehicle on udpin host:port until SIGTERM/SIGHUP/SIGINT or `duration` wall s; write
    its SitlStats as JSON to `stats_path` on exit. `ready` is called once it listens; params:
    PX4 parameters set at boot (twin.sitl.params: checked by the caller). It
    speaks as system 1, component MAV_COMP_ID_AUTOPILOT1 (what ground stations look for)."""
    conn = open_connection(f"udpin:{host}:{port}", None, 1, mavlink.MAV_COMP_ID_AUTOPILOT1,
                           signing_key)
    vehicle = SitlVehicle(terrain, np.random.default_rng(seed), conn.mav, speed, start_xy,
                          faults=faults, autopilot=autopilot)
    vehicle.params.values.update(params or {})

    # A flag, not an exception: an exception raised from the handler can land inside
    # pymavlink's receive code, whose catch-all handlers would swallow it and keep serving.
    stopping = [False]

    def stop(*_):
        stopping[0] = True

    # SIGHUP (its terminal closed) as SIGTERM: the --stats file is written either way. One
    # already ignored (nohup) stays so.
    stops = [signal.SIGTERM] + ([signal.SIGHUP] if signal.getsignal(signal.SIGHUP)
                                 is not signal.SIG_IGN else [])
    old = {signum: signal.signal(signum, stop) for signum in stops}
    t_end = None if duration is None else time.monotonic() + duration
    if ready is not None:
        ready()
    try:
        while not stopping[0] and (t_end is None or time.monotonic() < t_end):
            now = time.monotonic()
            for _ in range(RECEIVE_BATCH):
                try:
                    msg = conn.recv_match(blocking=False)
                except Exception:  # anything pymavlink could not even turn into BAD_DATA
                    vehicle.stats.bad_frames += 1
                    continue
                if msg is None:
                    break
                vehicle.handle(msg, now)
            vehicle.advance(now)
            nxt = vehicle.wall0 + (vehicle.sim_time + vehicle.quadrotor.dt) / vehicle.speed
            time.sleep(min(max(nxt - time.monotonic(), 0.0), MAX_SLEEP_S))
    except (SystemExit, KeyboardInterrupt):
        pass
    finally:
        for signum, handler in old.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        conn.close()
        if stats_path is not None:
            Path(stats_path).write_text(json.dumps(vehicle.stats.summary(), indent=2) + "\n")
    return vehicle.stats


def stop_vehicle(proc: subprocess.Popen, timeout: float = 10.0) -> bool:
    """Stop a `bopomdp sitl` subprocess with SIGTERM (it then writes its --stats file);
    kill it if it is still running after `timeout` s, so none is ever left behind. Returns
    whether it stopped on SIGTERM: a vehicle deaf to SIGTERM is a bug its caller may fail on."""
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
        return True
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return False
