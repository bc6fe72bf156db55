"""A serial --link (DEVICE:BAUD) really opens and speaks MAVLink 2 both ways: the link's
end is a pseudo-terminal (the kernel's serial-line driver, as a USB radio's /dev/ttyUSB0
is), the other end reads and writes raw bytes, and pymavlink's own parser is the judge."""

from __future__ import annotations

import os
import select

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

from flight.links.mavlink.connection import parse_link_spec  # noqa: E402
from vehicle.mavlink import open_connection  # noqa: E402

WAIT_S = 10.0  # for bytes to cross the pty: microseconds when idle; generous for a loaded CI


def _read_frames(fd: int, parser, want: str) -> list:
    """Frames parsed from `fd` until one of type `want` arrives (or WAIT_S passes)."""
    frames = []
    while not any(f.get_type() == want for f in frames):
        ready, _, _ = select.select([fd], [], [], WAIT_S)
        assert ready, f"no {want} within {WAIT_S} s"
        frames += parser.parse_buffer(os.read(fd, 4096)) or []
    return frames


def test_a_serial_link_speaks_mavlink2_both_ways():
    master, slave = os.openpty()
    try:
        device, baud = parse_link_spec(f"{os.ttyname(slave)}:57600")
        assert baud == 57600
        conn = open_connection(device, baud, source_system=255, source_component=190)
        try:
            vehicle = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            frame = vehicle.heartbeat_encode(mavutil.mavlink.MAV_TYPE_QUADROTOR,
                                             mavutil.mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                             mavutil.mavlink.MAV_STATE_STANDBY)
            os.write(master, frame.pack(vehicle))
            got = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=WAIT_S)
            assert got is not None and got.get_srcSystem() == 1
            assert got.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
            conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                       1, 0, 0, 0, 0, 0, 0)
            parser = mavutil.mavlink.MAVLink(None)
            parser.robust_parsing = True
            frames = _read_frames(master, parser, "COMMAND_LONG")
            cmd = next(f for f in frames if f.get_type() == "COMMAND_LONG")
            assert cmd.command == mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM
            assert cmd.param1 == 1 and cmd.get_srcSystem() == 255
            assert cmd.get_msgbuf()[0] == 0xFD  # MAVLink 2 on the wire (its start byte)
        finally:
            conn.close()
    finally:
        os.close(master)
        os.close(slave)
