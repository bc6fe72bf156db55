"""Which autopilot the twin's MAVLink vehicle announces itself as, and how that autopilot
names and numbers its modes (pymavlink's tables, vehicle.mavlink).

The commander flies tasks (hold, take-off, land, offboard); an `Autopilot` maps the modes a
client asks for to those tasks and names the mode the heartbeat reports:
- PX4 (the default): POSCTL and LOITER hold, TAKEOFF climbs to MIS_TAKEOFF_ALT, LAND lands,
  OFFBOARD follows setpoints (only when they stream, with the offboard-loss failsafe).
  NAV_TAKEOFF's param7 is an altitude above mean sea level: the twin's world z.
- ArduPilot (ArduCopter): STABILIZE, ALT_HOLD, LOITER and POSHOLD hold, LAND lands, GUIDED
  follows SET_POSITION_TARGET_LOCAL_NED with no priming and no loss failsafe (it holds the
  last target); NAV_TAKEOFF is accepted in GUIDED only, param7 metres above home.
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from vehicle.mavlink import (
    arducopter_custom_mode,
    arducopter_mode_name,
    px4_custom_mode,
    px4_mode_name,
)

HOLD, TAKEOFF, LAND, OFFBOARD = "hold", "takeoff", "land", "offboard"


@dataclass(frozen=True)
class Autopilot:
    """name: "px4" or "ardupilot"; mav_autopilot: its MAV_AUTOPILOT; ground_mode: the mode
    it boots in; tasks: {mode name: task}; takeoff_mode, landing_mode, offboard_mode,
    hold_mode: the modes the commander enters for those tasks (a take-off in ArduPilot
    stays in GUIDED); offboard_needs_stream: OFFBOARD is refused without fresh setpoints and
    has the loss failsafe (PX4); takeoff_relative: NAV_TAKEOFF param7 is above home
    (ArduPilot), not AMSL (PX4); pilot_mode: the mode a pilot's RC switch takes it to, to
    fly it by hand (position hold on centred sticks: PX4's POSCTL, ArduCopter's LOITER)."""

    name: str
    mav_autopilot: int
    ground_mode: str
    tasks: dict
    takeoff_mode: str
    landing_mode: str
    offboard_mode: str
    hold_mode: str
    offboard_needs_stream: bool
    takeoff_relative: bool
    pilot_mode: str

    def custom_mode(self, mode: str) -> int:
        """The heartbeat's custom_mode of a mode name."""
        return px4_custom_mode(mode) if self.name == "px4" else arducopter_custom_mode(mode)

    def mode_name(self, custom_mode: int) -> str:
        """The mode name of a custom_mode a client sent ("UNKNOWN" for none)."""
        return (px4_mode_name(custom_mode) if self.name == "px4"
                else arducopter_mode_name(custom_mode))

    def commanded_mode(self, param2: float, param3: float) -> str:
        """The mode a MAV_CMD_DO_SET_MODE asks for: PX4 takes the main mode in param2 and the
        sub mode in param3 (as MAVSDK and QGroundControl send it), ArduPilot its custom mode
        number in param2. ValueError for a NaN."""
        if self.name == "px4":
            return self.mode_name((int(param2) << 16) | (int(param3) << 24))
        return self.mode_name(int(param2))


PX4 = Autopilot("px4", mavlink.MAV_AUTOPILOT_PX4, "POSCTL",
                {"POSCTL": HOLD, "LOITER": HOLD, "TAKEOFF": TAKEOFF, "LAND": LAND,
                 "OFFBOARD": OFFBOARD},
                takeoff_mode="TAKEOFF", landing_mode="LAND", offboard_mode="OFFBOARD",
                hold_mode="LOITER", offboard_needs_stream=True, takeoff_relative=False,
                pilot_mode="POSCTL")
ARDUPILOT = Autopilot("ardupilot", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, "STABILIZE",
                      {"STABILIZE": HOLD, "ALT_HOLD": HOLD, "LOITER": HOLD, "POSHOLD": HOLD,
                       "LAND": LAND, "GUIDED": OFFBOARD},
                      takeoff_mode="GUIDED", landing_mode="LAND", offboard_mode="GUIDED",
                      hold_mode="LOITER", offboard_needs_stream=False, takeoff_relative=True,
                      pilot_mode="LOITER")
AUTOPILOTS = {a.name: a for a in (PX4, ARDUPILOT)}
