"""Reading a recording back with rerun's own reader (tests, and `bopomdp view` before it
lists, photographs or opens one), and finding a run folder's recordings."""

from __future__ import annotations

from pathlib import Path

RECORDING, RESUMED_RECORDING = "flight.rrd", "flight-resume.rrd"
_RESUMED_STEM = RESUMED_RECORDING.removesuffix(".rrd")


def _resume_number(path: Path) -> int:
    """1 for flight-resume.rrd, N for flight-resume-N.rrd, 0 for anything else."""
    stem = path.name.removesuffix(".rrd")
    if stem == _RESUMED_STEM:
        return 1
    head, _, n = stem.rpartition("-")
    return int(n) if head == _RESUMED_STEM and n.isdigit() and int(n) >= 2 else 0


def recordings_of(run: Path) -> list[Path]:
    """A run folder's recordings, in flight order: flight.rrd, then one per resume
    (flight-resume.rrd, flight-resume-2.rrd, ...: the part flown after each `--resume`).
    `run` may be an .rrd file."""
    if run.is_file():
        return [run]
    resumed = sorted((p for p in run.glob(f"{_RESUMED_STEM}*.rrd") if _resume_number(p)),
                     key=_resume_number)
    return [p for p in (run / RECORDING,) if p.is_file()] + resumed


def next_recording(run: Path, resumed: bool) -> Path:
    """Where a flight records: flight.rrd, or for a resume the first of flight-resume.rrd,
    flight-resume-2.rrd, ... not yet written, so resuming twice keeps both parts."""
    if not resumed:
        return run / RECORDING
    n = max((_resume_number(p) for p in recordings_of(run)), default=0)
    return run / (RESUMED_RECORDING if n == 0 else f"{_RESUMED_STEM}-{n + 1}.rrd")


def recording_complete(path: Path) -> bool:
    """Whether an .rrd file ends with the footer rerun writes on disconnect (a recording cut
    short by a crash has none, and rerun's reader then cannot index it as a store)."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            RrdReader(str(path)).store()
        except Exception:  # rerun raises its own kinds for a missing footer
            return False
    return True


def _import_rerun_quietly() -> None:
    """Import rerun with its Rust log lines off, unless RUST_LOG is set or it is imported."""
    import os
    import sys

    if "rerun" in sys.modules or "RUST_LOG" in os.environ:
        return
    os.environ["RUST_LOG"] = "off"
    try:
        import rerun.chunk  # noqa: F401
    finally:
        del os.environ["RUST_LOG"]


def read_entities(path: Path) -> dict[str, dict]:
    """Per entity path of an .rrd file: rows per `step` value and whether it is static (has
    static rows alone: a plot's series style is static, its points are not), read with
    rerun's own reader (for tests and `bopomdp view`). rerun's own log lines are off
    (RUST_LOG, read when rerun is first imported), so a damaged file is the caller's one
    line; only for that import, so that processes started later (a viewer) log as ever."""
    import warnings

    _import_rerun_quietly()

    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    out: dict[str, dict] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a missing footer: see recording_complete
        chunks = list(RrdReader(str(path)).stream())
    for chunk in chunks:
        entity = str(chunk.entity_path)
        info = out.setdefault(entity, {"rows": 0, "static": True, "steps": {}})
        info["rows"] += chunk.num_rows
        info["static"] &= chunk.is_static
        if "step" in chunk.timeline_names:
            batch = chunk.to_record_batch()
            steps = pc.cast(batch.column("step"), "int64").to_pylist()
            for s in steps:
                info["steps"][s] = info["steps"].get(s, 0) + 1
    return out
