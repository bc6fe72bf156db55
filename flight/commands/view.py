"""`bopomdp view RUN`: open a run's recordings in the rerun viewer (both parts of a resumed
flight: flight.rrd and flight-resume.rrd), with --check list what they hold, or with
--screenshot take a picture of them in rerun's web viewer in headless Chromium (no display
needed: flight.output.web_viewer)."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

from flight.config import ConfigError
from flight.output.durable import is_open_file_at
from flight.output.recorder import viewer_executable
from flight.output.rrd import read_entities, recordings_of

# What every rerun recording holds, logged by rerun itself (its properties): no data.
RERUN_OWN_ENTITIES = ("/__properties",)


def _entities(path: Path) -> dict[str, dict]:
    """read_entities(path); ConfigError naming the file if rerun cannot read it, or if it
    holds nothing but rerun's own properties (an empty recording: a blank viewer, or a
    screenshot of one, exit 0)."""
    try:
        entities = read_entities(path)
    except Exception as exc:  # rerun's reader raises its own kinds on a damaged file
        raise ConfigError(f"cannot read recording {path}: {exc}") from None
    if not set(entities) - set(RERUN_OWN_ENTITIES):
        raise ConfigError(f"recording {path} holds nothing to show (no entity logged in it)")
    return entities


def run(args: argparse.Namespace) -> int:
    """Open or list; returns the exit status."""
    paths = recordings_of(Path(args.run))
    if not paths:
        raise ConfigError(f"no recording at {args.run} (fly with --rerun file to write one)")
    # Read back first, whatever is asked: a damaged recording is one line, never a
    # screenshot of rerun's welcome page with exit 0 nor a blank viewer. rerun's reader
    # streams a recording cut short (a killed flight's has no footer) up to its last whole
    # chunk; what it refuses (not an .rrd, no recording in it) the viewer has nothing of.
    contents = [_entities(path) for path in paths]
    if args.check:
        for path, entities in zip(paths, contents, strict=True):
            if len(paths) > 1:
                print(f"{path.name}:")
            for name, info in sorted(entities.items()):
                kind = "static" if info["static"] else f"{len(info['steps'])} steps"
                print(f"{name}: {info['rows']} rows, {kind}")
        return 0
    if args.screenshot is not None:
        from flight.output.web_viewer import screenshot

        screenshot(paths, Path(args.screenshot))
        # Not into the picture: `--screenshot /dev/stdout` (or a path that is stdout's file)
        # streams the PNG there, and a line after it would be trailing bytes past its end.
        to_stdout = is_open_file_at(1, args.screenshot)  # (descriptor 1 is always open:
        # flight.output.console.open_closed_standard_streams)
        print(f"wrote {args.screenshot}", file=sys.stderr if to_stdout else sys.stdout)
        return 0
    names = " ".join(str(p) for p in paths)
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ConfigError("no display to open the viewer on; copy the recordings to a machine "
                          f"with one and run `rerun {names}`, or use `bopomdp view --check` "
                          f"or `--screenshot PNG`")
    viewer = viewer_executable()
    if viewer is None:
        raise ConfigError(f"no rerun viewer beside this Python or on PATH to open {names}")
    return subprocess.call([str(viewer), *map(str, paths)])
