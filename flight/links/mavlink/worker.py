"""The MAVLink link's worker process: it owns the connection, so that the setpoint stream
never waits for the mission's (GIL-bound) planner.

Every loop (at most 5 ms apart: it sleeps in select() on the socket until a message
arrives, the next setpoint or heartbeat is due, or 5 ms pass for the mission's queue) it
1. forwards the vehicle's telemetry (FORWARDED types) to the mission's process;
2. takes the mission's requests;
3. runs the link-loss failsafe: no heartbeat *or* no finite pose for link_loss_s: hold the
   last setpoint; still lost link_loss_land_s later: NAV_LAND, and no more setpoints;
4. sends the current stream's setpoint at the setpoint rate, refusing (and holding before)
   any outside the geofence, and the ground station's heartbeat at 1 Hz.
A mission that dies without closing the link (SIGKILL) is seen in step 2 by its pid
(flight.lifeline): the worker commands NAV_LAND and exits. So does a close while a stream
still flies the vehicle (a mission interrupted by Ctrl-C, SIGTERM or SIGHUP holds, then
closes without landing): it left the vehicle hovering without setpoints, to the
autopilot's own offboard-loss failsafe; a mission that landed stopped its stream first.

Messages, over two multiprocessing queues:
  mission -> worker (inbox): ("send", message name, fields) a MAVLink message to send;
    ("stream", id, stream, t0) start a setpoints.Stream at vehicle time t0 (None: now);
    ("stop_stream",); ("close",).
  worker -> mission (outbox): ("msg", type, fields, wall) a telemetry message;
    ("ready",) once the connection is open; ("stream_started", vehicle s, id);
    ("event", name, ...) one of EVENTS;
    ("stats", {"sent", "refused", "max_gap_s"}) on close; ("error", text) it cannot run.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import queue
import select
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight.lifeline import ignore_ctrl_c, parent_gone
from flight.links.failsafe import Geofence, Watchdog
from flight.links.mavlink.clock import VehicleClock
from flight.links.mavlink.setpoints import (
    Hold,
    HoldHere,
    Setpoint,
    Stream,
    setpoint_at,
    setpoint_message_fields,
)
from vehicle.frames import LocalFrame
from vehicle.mavlink import open_connection

FORWARDED = frozenset({"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "DISTANCE_SENSOR",
                       "COMMAND_ACK", "SYS_STATUS", "STATUSTEXT", "ODOMETRY",
                       "EXTENDED_SYS_STATE"})
EVENTS = ("link_lost_hold", "link_lost_land", "link_recovered", "stream_refused_link_lost",
          "fence_refused")
GCS_SYSTEM, GCS_COMPONENT = 255, 190  # a ground station's usual ids (QGroundControl's)
MAX_SLEEP_S = 0.005
RECEIVE_BATCH = 500  # messages read per loop at most, so that sending is never starved


def run_worker(device: str, baud: int | None, signing_key: bytes | None, fence: Geofence,
               frame: LocalFrame, rate_hz: float, link_loss_s: float, link_loss_land_s: float,
               inbox: mp.Queue, outbox: mp.Queue, mission_pid: int | None = None) -> None:
    """The worker process's entry point (see the module docstring). mission_pid: the
    mission's process; once it is gone the worker lands the vehicle and exits."""
    ignore_ctrl_c()  # Ctrl-C is the mission's: it lands
    try:
        conn = open_connection(device, baud, GCS_SYSTEM, GCS_COMPONENT, signing_key)
    except Exception as exc:  # socket errors, bad device: reported as one line
        words = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        outbox.put(("error", f"cannot open {device}: {words}"))  # not "[Errno 98] ..."
        return
    outbox.put(("ready",))  # the link's timeouts start now, not at the (slow) spawn
    try:
        SetpointWorker(conn, fence, frame, rate_hz, link_loss_s, link_loss_land_s, inbox,
                       outbox, mission_pid).run()
    finally:
        conn.close()


class SetpointWorker:
    """The loop of the worker process, over an open pymavlink connection `conn`."""

    def __init__(self, conn, fence: Geofence, frame: LocalFrame, rate_hz: float,
                 link_loss_s: float, link_loss_land_s: float, inbox: mp.Queue,
                 outbox: mp.Queue, mission_pid: int | None = None) -> None:
        self.conn, self.mav = conn, conn.mav
        self.mission_pid = mission_pid
        self.fence, self.frame = fence, frame
        self.period = 1.0 / rate_hz
        self.link_loss_s, self.link_loss_land_s = link_loss_s, link_loss_land_s
        self.inbox, self.outbox = inbox, outbox
        self.clock = VehicleClock()
        self.stream: Stream | None = None
        self.t0_vehicle = 0.0  # the current stream's start, vehicle s
        self.target = (1, 1)  # the vehicle's (system, component), from its heartbeat
        self.locked = False  # the target is the first autopilot's that heartbeated
        self.last_good: Setpoint | None = None  # the last setpoint sent
        # Link loss = no HEARTBEAT *or* no (finite) LOCAL_POSITION_NED for link_loss_s: a
        # vehicle whose heartbeat stopped is not trusted, one without a pose cannot be flown.
        self.heartbeat = Watchdog()
        self.pose = Watchdog()
        self.lost_since: float | None = None
        self.landed_fs = False  # the link-loss landing was commanded: no more streams
        self.landing_sent = 0.0
        now = time.monotonic()
        self.next_sp = self.next_hb = now
        self.sent = self.refused = 0
        self.max_gap = 0.0
        self.last_sent: float | None = None

    def run(self) -> None:
        while True:
            now = time.monotonic()
            self.receive(now)
            if not self.requests(now):
                return
            self.link_loss(now)
            if self.stream is not None and now >= self.next_sp:
                self.send_setpoint(now)
            if now >= self.next_hb:
                self.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                        0, 0, 0)
                self.next_hb = now + 1.0
            due = self.next_hb if self.stream is None else min(self.next_sp, self.next_hb)
            self.sleep(min(due - time.monotonic(), MAX_SLEEP_S))

    def sleep(self, seconds: float) -> None:
        """Wait up to `seconds` for the vehicle to send something (never spinning: with no
        stream to send, the loop used to find its next setpoint always due)."""
        if seconds <= 0:
            return
        fd = getattr(self.conn, "fd", None)
        if fd is None:
            time.sleep(seconds)
        else:
            select.select([fd], [], [], seconds)

    # --- 1. telemetry in ------------------------------------------------------------------
    def receive(self, now: float) -> None:
        for _ in range(RECEIVE_BATCH):
            try:
                msg = self.conn.recv_match(blocking=False)
            except Exception:  # a corrupt frame pymavlink could not turn into BAD_DATA
                continue
            if msg is None:
                return
            mtype = msg.get_type()
            if mtype not in FORWARDED:
                continue
            source = (msg.get_srcSystem(), msg.get_srcComponent())
            if mtype == "HEARTBEAT":
                # The vehicle is the first autopilot heard; a ground station's, a camera's,
                # a gimbal's or a companion computer's heartbeat (MAV_AUTOPILOT_INVALID),
                # or another vehicle's, is not its: taken for it, its mode 0 and disarmed
                # flags were a pilot's takeover, its silence the link's.
                if (msg.type == mavlink.MAV_TYPE_GCS
                        or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID
                        or (self.locked and source != self.target)):
                    continue
                self.target, self.locked = source, True
                self.heartbeat.feed(now)
            elif self.locked and source[0] != self.target[0]:
                continue  # another vehicle's telemetry (its own system id)
            elif mtype in ("LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY"):
                if mtype != "ATTITUDE" and all(math.isfinite(v) for v in (msg.x, msg.y, msg.z)):
                    self.pose.feed(now)
                if mtype != "ODOMETRY":  # its time base is checked by the link
                    self.clock.observe(now, msg.time_boot_ms / 1000.0)
            self.outbox.put(("msg", mtype, msg.to_dict(), now))

    # --- 2. the mission's requests ----------------------------------------------------------
    def requests(self, now: float) -> bool:
        """Handle every queued request; False once asked to close, or once the mission's
        process is gone (a SIGKILL runs no close): then the vehicle is told to land, not
        left flying the last stream."""
        if self.mission_pid is not None and parent_gone(self.mission_pid):
            self.land()
            return False
        while True:
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                return True
            op = item[0]
            if op == "close":
                if self.stream is not None:  # still flying it: see the module docstring
                    self.land()
                self.outbox.put(("stats", dict(sent=self.sent, refused=self.refused,
                                               max_gap_s=self.max_gap)))
                return False
            if op == "send":
                _, name, kwargs = item
                kwargs = dict(kwargs)
                kwargs.setdefault("target_system", self.target[0])
                kwargs.setdefault("target_component", self.target[1])
                getattr(self.mav, name + "_send")(**kwargs)
            elif op == "stream":
                self.start_stream(item[1], item[2], item[3], now)
            elif op == "stop_stream":
                self.stream = None

    def land(self) -> None:
        """MAV_CMD_NAV_LAND, once, as the worker leaves a vehicle it was flying."""
        self.mav.command_long_send(self.target[0], self.target[1],
                                   mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)

    def start_stream(self, stream_id: int, stream: Stream, t0: float | None,
                     now: float) -> None:
        if self.lost_since is not None or self.landed_fs:
            # Link lost: keep holding (or landing); the mission is told to wait.
            self.outbox.put(("stream_started", self.clock.now(now) or 0.0, stream_id))
            self.outbox.put(("event", "stream_refused_link_lost", now))
            return
        if isinstance(stream, HoldHere):
            last = self.last_good
            stream = Hold(np.array(last.position if last is not None else stream.fallback,
                                   float), last.yaw if last is not None else 0.0)
        self.stream = stream
        self.t0_vehicle = t0 if t0 is not None else (self.clock.now(now) or 0.0)
        self.outbox.put(("stream_started", self.t0_vehicle, stream_id))

    # --- 3. the link-loss failsafe ----------------------------------------------------------
    def link_loss(self, now: float) -> None:
        silent = max(self.heartbeat.silent_for(now), self.pose.silent_for(now))
        if silent > self.link_loss_s and not (self.landed_fs and self.lost_since is None):
            if self.lost_since is None:
                self.lost_since = now
                # Hold only a running stream: after stop_stream (landing) none restarts.
                if self.stream is not None and self.last_good is not None:
                    self.stream = Hold(self.last_good.position, self.last_good.yaw)
                self.outbox.put(("event", "link_lost_hold", now))
            if (now - self.lost_since > self.link_loss_land_s
                    and now - self.landing_sent > 1.0):
                self.mav.command_long_send(self.target[0], self.target[1],
                                           mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
                self.landing_sent = now
                self.outbox.put(("event", "link_lost_land", now))
                self.stream = None  # a landing vehicle gets no more offboard setpoints
                self.landed_fs = True
        elif self.lost_since is not None and silent <= self.link_loss_s:
            self.lost_since = None  # back in time: keep holding; the mission goes on
            self.outbox.put(("event", "link_recovered", now))

    # --- 4. the setpoint stream -------------------------------------------------------------
    def send_setpoint(self, now: float) -> None:
        vnow = self.clock.now(now)
        t = 0.0 if vnow is None else vnow - self.t0_vehicle
        sp: Setpoint | None
        sp, _ = setpoint_at(self.stream, max(t, 0.0))
        if not bool(self.fence.contains(sp.position)):
            self.refused += 1
            if self.refused == 1 or self.refused % 50 == 0:
                self.outbox.put(("event", "fence_refused", sp.position.tolist()))
            last = self.last_good
            self.stream = Hold(last.position, last.yaw) if last is not None else None
            sp = last
        if sp is not None:
            boot_ms = int(1000 * (vnow if vnow is not None else 0.0))
            self.mav.set_position_target_local_ned_send(
                **setpoint_message_fields(sp, boot_ms, *self.target, self.frame))
            self.sent += 1
            if self.last_sent is not None:
                self.max_gap = max(self.max_gap, now - self.last_sent)
            self.last_sent = now
            self.last_good = sp
        self.next_sp = max(self.next_sp + self.period, now)
