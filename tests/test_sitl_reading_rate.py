"""The MAVLink link takes every DISTANCE_SENSOR message of an action: flown over real UDP
against `bopomdp sitl`, through a relay that parses every datagram the vehicle sends with
pymavlink's own parser and counts the downward DISTANCE_SENSOR messages independently of
the link."""

from __future__ import annotations

import os
import socket
import threading

import numpy as np

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from flight.links.mavlink.link import MavlinkConfig, MavlinkLink  # noqa: E402
from planner.actions import ActionSet, Pose  # noqa: E402
from tests.support import sitl_process  # noqa: E402
from twin.sitl.telemetry import FAST_STREAM_S  # noqa: E402


class CountingRelay:
    """A UDP relay on 127.0.0.1: datagrams to `port` go to the vehicle on `vehicle_port`,
    the vehicle's back to the last sender; every vehicle datagram is parsed and the
    time_boot_ms of each downward DISTANCE_SENSOR kept (`stamps`, vehicle s)."""

    def __init__(self, vehicle_port: int) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.port = self.front.getsockname()[1]
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.client = None
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.stamps: list[float] = []
        self.lock = threading.Lock()
        self.running = True
        for sock in (self.front, self.back):
            sock.settimeout(0.1)
        self.threads = [threading.Thread(target=self._up, daemon=True),
                        threading.Thread(target=self._down, daemon=True)]
        for t in self.threads:
            t.start()

    def _up(self) -> None:
        while self.running:
            try:
                data, self.client = self.front.recvfrom(65536)
            except TimeoutError:
                continue
            self.back.sendto(data, self.vehicle)

    def _down(self) -> None:
        while self.running:
            try:
                data = self.back.recv(65536)
            except TimeoutError:
                continue
            for m in self.parser.parse_buffer(data) or []:
                if (m.get_type() == "DISTANCE_SENSOR"
                        and m.orientation == mavlink.MAV_SENSOR_ROTATION_PITCH_270):
                    with self.lock:
                        self.stamps.append(m.time_boot_ms / 1000.0)
            if self.client is not None:
                self.front.sendto(data, self.client)

    def between(self, t0: float, t1: float) -> int:
        with self.lock:
            return sum(t0 <= t <= t1 for t in self.stamps)

    def close(self) -> None:
        self.running = False
        for t in self.threads:
            t.join()
        self.front.close()
        self.back.close()


def test_every_distance_sensor_message_of_an_action_is_a_reading():
    flown = []
    with sitl_process("--speed", "5", "--start", "0,0") as port:
        relay = CountingRelay(port)
        try:
            link = MavlinkLink(f"mavlink://127.0.0.1:{relay.port}", (-5.0, 5.0, -5.0, 5.0),
                               MavlinkConfig(link_timeout=8.0))
            try:
                link.start(Pose(0.0, 0.0, 0.0), 3.0)
                actions = ActionSet()
                for k in (2, 0, 2):  # straight on, the sharp left, straight on
                    flown.append(link.fly(actions.all_actions(link.pose())[k]))
                link.land()
            finally:
                link.close()
        finally:
            relay.close()
    for samples in flown:
        t0, t1 = samples.info.window_s
        received = relay.between(t0, t1)
        # The link's rows are exactly the messages the relay parsed in the action's window
        # (each message is one row, valid or not), ...
        assert len(samples.z) == received
        # ... and the vehicle's rate: one message a FAST_STREAM_S of its clock, so the
        # window holds its duration / FAST_STREAM_S of them, within one (and one more for a
        # stream period that a loaded sim tick can stretch by a control tick).
        assert abs(received - (t1 - t0) / FAST_STREAM_S) <= 2
        assert np.all(np.diff(samples.t) > 0)  # in order, none twice
        assert samples.valid.sum() >= len(samples.z) - 3  # 1 % dropouts in the model
