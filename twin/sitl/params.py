"""The twin's MAVLink vehicle's parameters, served over the MAVLink parameter protocol.

Ground stations and SDKs read and set PX4 parameters by name (MAVSDK's
`action.set_takeoff_altitude` writes MIS_TAKEOFF_ALT, QGroundControl reads the whole list
on connecting). The vehicle keeps the few PX4 parameters it actually obeys, each a
MAV_PARAM_TYPE_REAL32 with PX4's name, unit and default, and answers:
- PARAM_REQUEST_LIST: every parameter as PARAM_VALUE, with its index and the count;
- PARAM_REQUEST_READ (by name, or by index when param_index >= 0): that PARAM_VALUE;
- PARAM_SET: the new value if it is finite and within the parameter's range (one of its
  choices, for an enumeration), else the value
  is kept; either way the reply is PARAM_VALUE with the value now held, as the protocol
  asks, so a refused set shows as a mismatch. An unknown name gets no reply (PX4's rule).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its PX4 name, default, inclusive range and meaning; choices: the
    values an enumeration takes here (None: any in the range)."""

    name: str
    default: float
    low: float
    high: float
    meaning: str
    choices: tuple[float, ...] | None = None

    def accepts(self, value: float) -> bool:
        """Whether `value` may be set."""
        return (math.isfinite(value) and self.low <= value <= self.high
                and (self.choices is None or value in self.choices))


# PX4's names and meanings (PX4's parameter reference); the defaults are PX4's where the
# twin's 27 g airframe flies them, otherwise the airframe's (PX4's in brackets).
PARAMS = (
    ParamSpec("MIS_TAKEOFF_ALT", 2.5, 0.3, 50.0,
              "takeoff altitude above home, m (NAV_TAKEOFF with param7 NaN, TAKEOFF mode)"),
    ParamSpec("COM_OF_LOSS_T", 1.0, 0.1, 60.0,
              "offboard loss timeout: wall s without a setpoint before it holds"),
    ParamSpec("COM_DISARM_LAND", 2.0, -1.0, 20.0,
              "auto-disarm this long after landing, s (<= 0: never)"),
    ParamSpec("COM_DISARM_PRFLT", 10.0, -1.0, 30.0,
              "auto-disarm this long after arming without taking off, s (<= 0: never)"),
    ParamSpec("MPC_LAND_SPEED", 0.5, 0.1, 3.0, "landing descent rate, m/s [0.7]"),
    ParamSpec("MPC_TKO_SPEED", 1.0, 0.3, 3.0, "take-off climb rate, m/s [1.5]"),
    ParamSpec("MPC_XY_VEL_MAX", 2.0, 0.5, 5.0, "horizontal velocity limit, m/s [12]"),
    ParamSpec("MPC_Z_VEL_MAX_UP", 1.0, 0.5, 3.0, "climb velocity limit, m/s [3]"),
    ParamSpec("MPC_Z_VEL_MAX_DN", 1.0, 0.5, 3.0, "descent velocity limit, m/s [1.5]"),
    # PX4's values: 0 Position mode, 1 Altitude mode, 2 Manual, 3 Return, 4 Land, 5 Hold,
    # 6 Terminate, 7 Disarm; the twin flies 0, 4 and 5. PX4's default 0 (the pilot's
    # position mode) needs an RC the twin has not: it lands, as PX4 without one.
    ParamSpec("COM_OBL_RC_ACT", 4.0, 0.0, 7.0,
              "offboard loss action after the hold: 0 position mode (POSCTL), 4 land, 5 hold "
              "(AUTO_LOITER) [0]", choices=(0.0, 4.0, 5.0)),
)


class ParameterTable:
    """The values, and the protocol: `handle(msg)` returns the PARAM_VALUE replies as
    (name, value, index) tuples for the caller to send."""

    def __init__(self, specs: tuple[ParamSpec, ...] = PARAMS) -> None:
        self.specs = specs
        self.values = {s.name: float(s.default) for s in specs}
        self._index = {s.name: i for i, s in enumerate(specs)}

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def _reply(self, name: str) -> tuple[str, float, int]:
        return name, self.values[name], self._index[name]

    def handle(self, msg) -> list[tuple[str, float, int]]:
        mtype = msg.get_type()
        if mtype == "PARAM_REQUEST_LIST":
            return [self._reply(s.name) for s in self.specs]
        if mtype == "PARAM_REQUEST_READ":
            if 0 <= int(msg.param_index) < len(self.specs):
                return [self._reply(self.specs[int(msg.param_index)].name)]
            name = param_name(msg.param_id)
            return [self._reply(name)] if name in self.values else []
        if mtype == "PARAM_SET":
            name = param_name(msg.param_id)
            if name not in self.values:
                return []
            spec = self.specs[self._index[name]]
            value = float(msg.param_value)
            if spec.accepts(value):
                self.values[name] = value
            return [self._reply(name)]
        return []


def param_name(param_id) -> str:
    """A param_id field as text: pymavlink gives str (or bytes), NUL-padded to 16."""
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return str(param_id).split("\x00", 1)[0].strip()
