"""`bopomdp sitl`: the MuJoCo twin as a PX4-like MAVLink vehicle (twin.sitl) on a UDP port."""

from __future__ import annotations

import argparse
import math
import socket
from pathlib import Path

import numpy as np

from flight.config import ConfigError
from flight.limits import MAX_SEED
from flight.mission.streams import terrain_stream
from flight.output.durable import can_write_file
from twin.models.terrain_gen import make_terrain
from twin.sitl.autopilot import AUTOPILOTS
from twin.sitl.link_faults import RANGE_FAULTS, LinkFaults
from twin.sitl.params import PARAMS
from twin.sitl.server import serve


def boot_params(words: list[str] | None) -> dict[str, float]:
    """The parameters --param NAME=VALUE sets at boot, each checked as PARAM_SET is."""
    specs = {spec.name: spec for spec in PARAMS}
    out = {}
    for word in words or ():
        name, eq, text = word.partition("=")
        spec = specs.get(name.strip())
        if not eq or spec is None:
            raise ConfigError(f"--param takes NAME=VALUE with NAME one of "
                              f"{', '.join(specs)}, got {word!r}")
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not spec.accepts(value):
            allowed = (", ".join(f"{v:g}" for v in spec.choices) if spec.choices is not None
                       else f"{spec.low:g} to {spec.high:g}")
            raise ConfigError(f"--param {spec.name} takes {allowed} ({spec.meaning}), got "
                              f"{text!r}")
        out[spec.name] = value
    return out


def link_faults(args: argparse.Namespace) -> LinkFaults:
    """The vehicle's test-only faults from --stop-heartbeat-after S and --range-fault
    KIND[@SIM_S | @DISTANCE_Mm]."""
    stop = args.stop_heartbeat_after
    if stop is not None and not stop >= 0:
        raise ConfigError(f"--stop-heartbeat-after must be >= 0, got {stop}")
    kind, start, after_m = None, 0.0, None
    if args.range_fault is not None:
        kind, _, at = args.range_fault.partition("@")
        metres = at.endswith("m")
        try:
            value = float(at.removesuffix("m")) if at else 0.0
        except ValueError:
            raise ConfigError(f"--range-fault takes KIND[@SIM_S] or KIND@METRESm, got "
                              f"{args.range_fault!r}") from None
        if not (math.isfinite(value) and value >= 0):
            what = "distance >= 0 m" if metres else "time >= 0 s"
            raise ConfigError(f"--range-fault's @{'METRESm' if metres else 'SIM_S'} must be a "
                              f"{what}, got {at!r}")
        if kind not in RANGE_FAULTS:
            raise ConfigError(f"--range-fault must be one of {', '.join(RANGE_FAULTS)}, got "
                              f"{kind!r}")
        start, after_m = (0.0, value) if metres else (value, None)
    takeover = args.pilot_takeover
    if takeover is not None and not (math.isfinite(takeover) and takeover >= 0):
        raise ConfigError(f"--pilot-takeover must be a distance >= 0 m, got {takeover}")
    return LinkFaults(heartbeat_stop_s=stop, range_fault=kind, range_fault_start=start,
                      range_fault_after_m=after_m, takeover_after_m=takeover)


def run(args: argparse.Namespace, signing_key: bytes | None) -> int:
    """Serve until SIGTERM, SIGINT or --duration; returns the exit status."""
    if not 0 < args.port < 65536:
        raise ConfigError(f"--port must be in 1..65535, got {args.port}")
    if not (math.isfinite(args.speed) and args.speed > 0):
        raise ConfigError(f"--speed must be a finite number > 0, got {args.speed}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration must be a finite number of seconds > 0, got "
                          f"{args.duration}")
    if not 0 <= args.seed <= MAX_SEED:
        raise ConfigError(f"--seed must be a non-negative integer, at most {MAX_SEED:,} "
                          f"(flight.limits), got {args.seed}")
    if args.stats:  # checked now, not when it is written at the end of a long session
        where = Path(args.stats)
        if not can_write_file(where):
            raise ConfigError(f"--stats {args.stats}: not a file that can be written (its "
                              f"folder must exist)")
    start = None
    if args.start is not None:
        try:
            x, y = (float(v) for v in args.start.split(","))
        except ValueError:
            raise ConfigError(f"--start takes X,Y in metres, got {args.start!r}") from None
        start = (x, y)
    faults = link_faults(args)
    params = boot_params(args.param)
    try:  # named here: the bind inside serve reported a bare "[Errno 98] ..."
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind((args.host, args.port))
    except OSError as exc:
        raise ConfigError(f"cannot listen on udp {args.host}:{args.port}: "
                          f"{exc.strerror or exc}") from None
    if args.autopilot not in AUTOPILOTS:
        raise ConfigError(f"--autopilot must be one of {', '.join(AUTOPILOTS)}, got "
                          f"{args.autopilot!r}")
    terrain = make_terrain(args.terrain, terrain_stream(args.seed), args.terrain_size)
    if start is not None and not terrain.contains(np.array(start))[0]:
        x0, x1, y0, y1 = terrain.bounds
        raise ConfigError(f"--start {start[0]:g},{start[1]:g} lies outside the terrain "
                          f"(x {x0:g} to {x1:g} m, y {y0:g} to {y1:g} m)")

    def ready() -> None:  # once it listens: a script may wait for this line
        print(f"sitl: {args.terrain} twin as {args.autopilot} on udp {args.host}:{args.port} "
              f"at {args.speed:g}x real time{' (signed)' if signing_key else ''}", flush=True)

    stats = serve(terrain, args.port, args.host, args.speed, signing_key, start, args.seed,
                  args.duration, Path(args.stats) if args.stats else None, ready=ready,
                  faults=faults, autopilot=AUTOPILOTS[args.autopilot], params=params)
    print(f"sitl: {stats.setpoints} setpoints, {stats.bad_frames} bad frames", flush=True)
    return 0
