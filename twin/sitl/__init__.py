"""`bopomdp sitl`: the MuJoCo twin as a PX4-like MAVLink vehicle on a UDP port.

vehicle      SitlVehicle: the twin's quadrotor (twin.quadrotor) under the commander, taking
             messages in and sending telemetry out; SitlStats, what it saw
commander    PX4-like arming, modes, take-off, landing and offboard rules
telemetry    the messages the vehicle sends, and when
params       the PX4 parameters it obeys, over the parameter protocol
rates        per-message telemetry rates (SET_MESSAGE_INTERVAL)
link_faults  faults of its MAVLink side for the failsafe tests (heartbeat stop, bad ranges)
server       the UDP server loop (`serve`) and stopping a sitl subprocess

What it speaks: HEARTBEAT (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, PX4 custom modes) and
SYS_STATUS and EXTENDED_SYS_STATE at 1 Hz wall time; LOCAL_POSITION_NED, ATTITUDE (the
vehicle's *estimate*) and DISTANCE_SENSOR (the twin's rangefinder model: downward,
MAV_SENSOR_ROTATION_PITCH_270, centimetres, signal_quality 1 and current = max when there is
no valid reading) at 25 Hz of sim time; time_boot_ms is sim time. COMMAND_LONG:
COMPONENT_ARM_DISARM, NAV_TAKEOFF (param7 = target altitude, local z up, m; no GPS here;
NaN: MIS_TAKEOFF_ALT above the ground), NAV_LAND, DO_SET_MODE, REQUEST_MESSAGE for
AUTOPILOT_VERSION, HOME_POSITION and EXTENDED_SYS_STATE, REQUEST_AUTOPILOT_CAPABILITIES,
SET_MESSAGE_INTERVAL and GET_MESSAGE_INTERVAL for the telemetry streams (the heartbeat stays
at 1 Hz); SET_MODE; every command is answered with COMMAND_ACK (unknown ones
MAV_RESULT_UNSUPPORTED), a requested message follows its ACK. HOME_POSITION is local only
(no GPS). The parameter protocol for the PX4 parameters it obeys (twin.sitl.params); the
mission protocol's download and clear (no mission is held; uploads are refused). These are
what MAVSDK asks for on connecting and to fly (README: examples/mavsdk_fly.py).
SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) with PX4's offboard rules: OFFBOARD is
refused unless setpoints arrived within the last 0.5 s; in OFFBOARD, COM_OF_LOSS_T (1 s
wall) without one holds position (AUTO_LOITER), and `loss_land_s` later it lands
(COM_OBL_RC_ACT 4; 0 hovers in POSCTL instead, 5 in AUTO_LOITER, until a client takes it
back: a resumed mission finds it in the air). Between
setpoints the position is extrapolated with the setpoint's velocity and acceleration (the
link streams at 30 Hz wall; at --speed 5 that is every 0.17 s of sim time).
The server listens on udpin HOST:PORT and answers whoever sends to it (pymavlink's udpin),
so a client connects with `--link mavlink://HOST:PORT` (udpout). With a signing key, its
frames are signed and unsigned frames are refused. NED and FRD appear here as in
vehicle.frames, nowhere else in the twin.
"""
