"""Whether the vehicle a mission connects to is already flying, and whether the mission may
take it back there (`bopomdp fly --resume` after a pilot's takeover, or after the mission's
process died and the autopilot's offboard-loss failsafe left it hovering).

The vehicle says it itself, in pymavlink's constants: armed is the heartbeat's base_mode
flag MAV_MODE_FLAG_SAFETY_ARMED, in the air is EXTENDED_SYS_STATE's landed_state
MAV_LANDED_STATE_IN_AIR. Disarmed, or armed and MAV_LANDED_STATE_ON_GROUND, it stands on
the ground: the link arms and takes off as ever.

In the air, the link takes it back (stream a hold where it is, then OFFBOARD or GUIDED: no
arming, no take-off) from a mode a pilot flies or the autopilot holds in: running the
mission again is the operator's request to take the vehicle back, and the pilot can take
it again at any time with the mode switch (the mission then stops, mode_changed). It does
not take it from what the autopilot is doing on its own: a landing (landed_state
MAV_LANDED_STATE_LANDING, or a landing mode), a take-off, a return or a mission, which may
be a failsafe (a low battery, a lost RC): that is refused, naming the mode, with nothing
sent. Nor an armed vehicle that does not say whether it flies.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from flight.links.protocol import LinkError

# pymavlink's names (mavutil.px4_map, mavutil.mode_mapping_acm) of the modes flown by hand
# (manual, stabilised, acro, altitude, position) or held in (PX4's Hold is LOITER), and
# the mission's own mode.
PX4_TAKE_BACK = frozenset({"MANUAL", "STABILIZED", "ACRO", "RATTITUDE", "ALTCTL", "POSCTL",
                           "LOITER", "OFFBOARD"})
ARDUCOPTER_TAKE_BACK = frozenset({"STABILIZE", "ACRO", "ALT_HOLD", "LOITER", "POSHOLD",
                                  "BRAKE", "DRIFT", "SPORT", "GUIDED"})


def flying(armed: bool, landed_state: int | None, mode: str, px4: bool, spec: str) -> bool:
    """Whether the vehicle at `spec` flies and may be taken back (True) or stands on the
    ground (False); LinkError (one line) when it flies but is not to be taken back, or
    is armed without saying whether it flies (landed_state None: no EXTENDED_SYS_STATE).
    mode: its mode's pymavlink name."""
    if not armed or landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND:
        return False
    if landed_state is None or landed_state == mavlink.MAV_LANDED_STATE_UNDEFINED:
        raise LinkError(f"{spec} is armed and does not say whether it is in the air (no "
                        f"EXTENDED_SYS_STATE landed state): land and disarm it, or fly it "
                        f"from a vehicle that reports it")
    if landed_state == mavlink.MAV_LANDED_STATE_LANDING:
        raise LinkError(f"{spec} is landing ({mode}): a mission does not interrupt a "
                        f"landing; resume once it has landed")
    if landed_state != mavlink.MAV_LANDED_STATE_IN_AIR or mode not in (
            PX4_TAKE_BACK if px4 else ARDUCOPTER_TAKE_BACK):
        raise LinkError(f"{spec} is in the air in {mode}, the autopilot's own flight (a "
                        f"take-off, landing, return or mission, perhaps a failsafe's): not "
                        f"taken from it; switch it to a position or hold mode to resume")
    return True
