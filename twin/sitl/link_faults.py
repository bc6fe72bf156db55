"""Faults of the vehicle's MAVLink side, switched on by `bopomdp sitl` flags for the
failsafe tests (tests/test_sitl_faults.py): the heartbeat stops, or DISTANCE_SENSOR goes bad.
The twin's physical faults (pose loss, gusts, a weak motor...) are twin.faults'.
"""

from __future__ import annotations

from dataclasses import dataclass

RANGE_FAULTS = ("stuck", "invalid", "low")
# "low": the reading reported, m. Half the default minimum height above ground (the link's
# FailsafeConfig.min_height_agl, 0.3 m) and well inside the sensor's valid range (0.05 m up).
LOW_RANGE_M = 0.15


@dataclass(frozen=True)
class LinkFaults:
    """heartbeat_stop_s: stop sending HEARTBEAT this many wall seconds after arming
    (telemetry goes on), or None. range_fault: "stuck" (the last valid reading, repeated),
    "invalid" (signal_quality 1) or "low" (a valid LOW_RANGE_M reading, under the minimum
    height above ground: an obstacle just below), from range_fault_start sim s after
    arming, or, when range_fault_after_m is set, from when the vehicle's true position
    first lies that far (horizontally) from where it armed; or None. The distance ties the
    fault to the mission's actions (each flies its length), whereas a sim time also counts
    the hover while the client plans, which at --speed 5 grows five-fold on a loaded
    machine. takeover_after_m: a pilot takes over once the vehicle is that far from where
    it armed, as an RC mode switch does: the vehicle leaves OFFBOARD (GUIDED) for its hold
    mode and no longer follows setpoints; or None."""

    heartbeat_stop_s: float | None = None
    range_fault: str | None = None
    range_fault_start: float = 0.0
    range_fault_after_m: float | None = None
    takeover_after_m: float | None = None

    def __post_init__(self) -> None:
        if self.range_fault is not None and self.range_fault not in RANGE_FAULTS:
            raise ValueError(f"range fault must be one of {', '.join(RANGE_FAULTS)}, got "
                             f"{self.range_fault!r}")
        if self.heartbeat_stop_s is not None and not self.heartbeat_stop_s >= 0:
            raise ValueError(f"the heartbeat stop must be >= 0 s, got {self.heartbeat_stop_s}")
        for name, metres in (("range fault", self.range_fault_after_m),
                             ("takeover", self.takeover_after_m)):
            if metres is not None and not metres >= 0:
                raise ValueError(f"the {name}'s distance must be >= 0 m, got {metres}")

    def heartbeat_silenced(self, wall: float, armed_wall: float | None) -> bool:
        """Whether the heartbeat is silent at wall time `wall`."""
        return (self.heartbeat_stop_s is not None and armed_wall is not None
                and wall - armed_wall >= self.heartbeat_stop_s)

    def range_fault_at(self, sim_time: float, armed_sim: float | None,
                       farthest_m: float = 0.0) -> str | None:
        """The range fault active at sim time `sim_time`, the vehicle having been at most
        `farthest_m` from where it armed, or None."""
        if self.range_fault is None or armed_sim is None:
            return None
        if self.range_fault_after_m is not None:
            return self.range_fault if farthest_m >= self.range_fault_after_m else None
        return self.range_fault if sim_time - armed_sim >= self.range_fault_start else None
