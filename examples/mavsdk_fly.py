"""Fly `bopomdp sitl` with MAVSDK, a standard MAVLink SDK, as its users fly PX4.

Not a dependency of this project: install MAVSDK's native binding beside it, start a
vehicle, then run this (it exits 0 only if every step succeeded):

    pip install mavsdk                       # 4.x, which bundles its C++ library
    bopomdp sitl --terrain hills --port 14540 &
    python examples/mavsdk_fly.py 14540

It connects as a ground station, sets two telemetry rates and MIS_TAKEOFF_ALT, arms, takes
off, flies a 1 m square in OFFBOARD with position setpoints (MAVSDK streams them at 20 Hz),
leaves OFFBOARD, lands and waits for the vehicle to disarm on touchdown.
"""

import asyncio
import sys

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import PositionNedYaw

TAKEOFF_ALT_M = 2.0
SIDE_M = 1.0


async def fly(port: int) -> int:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=15.0)
        if system is None:
            print("no autopilot answered", file=sys.stderr)
            return 1
        telemetry, action = TelemetryAsync(system), ActionAsync(system)
        offboard = OffboardAsync(system)
        print("connected, autopilot", await system.autopilot_type())
        await telemetry.set_rate_position_velocity_ned(10.0)  # SET_MESSAGE_INTERVAL
        await telemetry.set_rate_landed_state(2.0)
        await action.set_takeoff_altitude(TAKEOFF_ALT_M)
        await action.arm()
        await action.takeoff()
        await asyncio.sleep(5)
        start = (await telemetry.position_velocity_ned()).position
        print(f"took off: NED ({start.north_m:+.2f}, {start.east_m:+.2f}, {start.down_m:+.2f}) m")
        worst = 0.0
        await offboard.set_position_ned(PositionNedYaw(start.north_m, start.east_m,
                                                       start.down_m, 0.0))
        await offboard.start()
        for dn, de in ((SIDE_M, 0.0), (SIDE_M, SIDE_M), (0.0, SIDE_M), (0.0, 0.0)):
            target = (start.north_m + dn, start.east_m + de)
            await offboard.set_position_ned(PositionNedYaw(*target, start.down_m, 0.0))
            await asyncio.sleep(3)
            p = (await telemetry.position_velocity_ned()).position
            miss = ((p.north_m - target[0]) ** 2 + (p.east_m - target[1]) ** 2) ** 0.5
            worst = max(worst, miss)
            print(f"corner ({dn:.0f}, {de:.0f}): {miss:.2f} m from the setpoint")
        await offboard.stop()
        await action.land()
        for _ in range(60):
            await asyncio.sleep(0.5)
            if not await telemetry.armed():
                print(f"landed and disarmed; worst corner miss {worst:.2f} m")
                return 0 if worst < 0.3 else 1
        print("still armed 30 s after land", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(asyncio.run(fly(int(sys.argv[1]) if len(sys.argv) > 1 else 14540)))
