"""stdout and stderr that refuse lines (flight.output.console): a reader gone (`| head`), a
full device (`> /dev/full`). They cost the lines, never the run: the flight or experiment
finishes its files; a full device is said in one line and turns status 0 into 1."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

FLY = ["fly", "--link", "kinematic", "--steps", "3", "--rerun", "off"]
EXPERIMENT = ["experiment", "--planners", "random,myopic", "--trials", "1", "--steps", "2",
              "--iterations", "10", "--workers", "1"]


def _run(args: list[str], stdout, stderr, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flight.cli", *args], stdout=stdout,
                          stderr=stderr, cwd=cwd, timeout=300)


def _reader_gone() -> int:
    """The write end of a pipe whose read end is already closed (`| head` once it has its
    lines): every write to it is EPIPE, whenever the command makes it."""
    read, write = os.pipe()
    os.close(read)
    return write


def _completed_flight(out: Path) -> None:
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["steps_flown"] == 3, summary


def test_a_flight_into_a_pipe_whose_reader_left_flies_on(tmp_path):
    # Was: "bopomdp: error: [Errno 32] Broken pipe", exit 2, after the first step.
    pipe = _reader_gone()
    try:
        done = _run([*FLY, "--out", str(tmp_path / "f")], pipe, subprocess.PIPE, tmp_path)
    finally:
        os.close(pipe)
    assert done.returncode == 0 and done.stderr == b"", done.stderr
    _completed_flight(tmp_path / "f")


def test_help_into_a_pipe_whose_reader_left_is_quiet(tmp_path):
    pipe = _reader_gone()
    try:
        done = _run(["fly", "--help"], pipe, subprocess.PIPE, tmp_path)
    finally:
        os.close(pipe)
    assert done.returncode == 0 and done.stderr == b"", done.stderr


def test_a_flight_with_stdout_on_a_full_device_finishes_and_says_so(tmp_path):
    with open("/dev/full", "w") as full:
        done = _run([*FLY, "--out", str(tmp_path / "f")], full, subprocess.PIPE, tmp_path)
    lines = done.stderr.decode().splitlines()
    assert done.returncode == 1, done.stderr
    assert len(lines) == 1 and lines[0].startswith("bopomdp: error: stdout refused its "
                                                   "lines (No space left"), lines
    _completed_flight(tmp_path / "f")


def test_an_experiment_with_stderr_on_a_full_device_writes_its_tables(tmp_path):
    # Was: its progress line's ENOSPC taken for the disk ("a full disk stopped the
    # experiment: writing results/trials.jsonl"), after the first run.
    out = tmp_path / "e"
    with open("/dev/full", "w") as full:
        done = _run([*EXPERIMENT, "--out", str(out)], subprocess.PIPE, full, tmp_path)
    assert done.returncode == 1  # nothing could say why: the status does
    assert b"Random" in done.stdout and b"Myopic" in done.stdout, done.stdout
    assert (out / "table1.md").is_file()
    assert len((out / "results" / "trials.jsonl").read_text().splitlines()) == 2


def _closed_standard_streams() -> None:
    """In the child before exec: stdin, stdout and stderr closed (`<&- >&- 2>&-`)."""
    for fd in (0, 1, 2):
        os.close(fd)


def test_an_experiment_with_its_standard_streams_closed_writes_its_tables(tmp_path):
    # Was exit 1 and no tables: Python set sys.stderr to None (the first retry note died in
    # an AttributeError), and the files opened next took descriptors 0-2, which every
    # worker then inherited as its stdin, stdout and stderr.
    out = tmp_path / "e"
    done = subprocess.run([sys.executable, "-m", "flight.cli", *EXPERIMENT, "--out", str(out)],
                          cwd=tmp_path, timeout=300, preexec_fn=_closed_standard_streams)
    assert done.returncode == 0
    assert (out / "table1.md").is_file()
    lines = (out / "results" / "trials.jsonl").read_text().splitlines()
    assert len(lines) == 2 and all(json.loads(line)["planner"] for line in lines)
    assert (out / ".lock").read_text().strip().isdigit()  # its pid, nothing else written in
