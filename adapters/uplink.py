"""The command uplink for ArduPilot vehicles, through pymavlink, on the links that carry their telemetry.

:class:`ArduPilotUplink` is a :class:`gcs.orders.CommandSink`.  Like MAVSDK's offboard
plugin it owns its timer and mode handling: ``apply`` only swaps in the core's latest
:class:`~gcs.orders.Orders`; its own thread, at ``rate_hz`` and also at the moment each
plan step's setpoint starts (on the injected clock, so a step is never a tick late: at
``--time-scale 4`` a 4 Hz tick is a whole second of the vehicles' time):

* **takes over** a vehicle ordered to COMMAND that is not yet in GUIDED:
  COMMAND_LONG MAV_CMD_DO_SET_MODE (param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
  param2 = GUIDED), checked against its COMMAND_ACK and its HEARTBEAT, retried with
  exponential backoff (0.5 s doubling to 4 s);
* **streams** the setpoint in force (the order's time-indexed setpoints, on the injected
  clock) as SET_POSITION_TARGET_LOCAL_NED, frame MAV_FRAME_LOCAL_NED, type mask
  "velocity + yaw" (position, acceleration and yaw rate ignored), ``vz`` = 0 so the
  altitude is held, yaw = the compass course.  Past the last setpoint it asks for zero
  velocity (hold).  ArduPilot brakes 3 s after the last setpoint (GUID_TIMEOUT), so a
  stalled uplink stops the vehicle rather than letting it fly on;
* **hands back** a vehicle ordered to RELEASE: DO_SET_MODE to its restore mode (AUTO
  resumes the mission at its current waypoint), with the same ACK check and backoff;
* **lets go** of a vehicle ordered to LET_GO: nothing more is sent to it, not even a mode
  change (a pilot has it);
* **watchdog**: a vehicle it commands that drops out of the orders is handed back, and if
  no orders come for ``watchdog_s`` (the core stalled) every vehicle is handed back.

It never sends to a system outside ``fleet_sysids`` (refused, logged and counted as
``command_refused``), whatever the orders say.  :meth:`stop` hands back every vehicle
still under command and waits (bounded) for them to confirm.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from adapters.links import LinkPacket, LinkSet
from adapters.mav import mavlink
from adapters.modes import custom_mode, mode_name
from gcs.clock import Clock
from gcs.counters import Counters
from gcs.errors import LinkError
from gcs.orders import Autopilot, OrderKind, Orders, VehicleOrder

_log = logging.getLogger("gcs.uplink")

VELOCITY_YAW_MASK = (  # SET_POSITION_TARGET_*: use vx, vy, vz and yaw; ignore the rest
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
_BACKOFF_FIRST_S, _BACKOFF_MAX_S = 0.5, 4.0


@dataclass
class _ModeRequest:
    """A mode change in progress: what we want, and when to ask again."""

    mode: str
    attempts: int = 0
    next_s: float = 0.0  # time.monotonic() of the next attempt
    acked: bool = False


@dataclass
class _Vehicle:
    order: VehicleOrder
    mode: str | None = None  # from its HEARTBEAT, as heard on the links
    request: _ModeRequest | None = None
    releasing: bool = False
    released: bool = False
    was_guided: bool = False  # it has been in our guided mode under this order
    abandoned: bool = False  # it left our mode (a pilot, a failsafe): never fought, wait for the core


class ArduPilotUplink:
    """Guided commands to ArduPilot fleet vehicles (see the module docstring)."""

    def __init__(self, links: LinkSet, fleet_sysids: Iterable[int], clock: Clock, counters: Counters, *,
                 rate_hz: float = 4.0, watchdog_s: float = 5.0, release_wait_s: float = 5.0) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        self._links = links
        self._fleet = frozenset(fleet_sysids)
        self._clock = clock
        self._counters = counters
        self._period_s = 1.0 / rate_hz
        self._watchdog_s = watchdog_s
        self._release_wait_s = release_wait_s
        self._lock = threading.Lock()
        self._orders: Orders | None = None
        self._orders_mono_s = time.monotonic()
        self._vehicles: dict[int, _Vehicle] = {}
        self._modes: dict[int, str] = {}  # sysid -> mode name from its heartbeat
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0
        links.add_listener(self._on_packet)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> ArduPilotUplink:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="uplink ardupilot", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Hand back every vehicle still under command, then stop."""
        if self._thread is None:
            return
        with self._lock:
            for v in self._vehicles.values():
                if not v.released and v.order.kind is OrderKind.COMMAND:
                    self._begin_release(v, "gcs stopping")
        deadline = time.monotonic() + self._release_wait_s
        while time.monotonic() < deadline:
            with self._lock:
                pending = [v for v in self._vehicles.values() if v.releasing and not v.released]
            if not pending:
                break
            time.sleep(0.05)
        self._stop.set()
        self._wake.set()
        self._thread.join()
        self._thread = None
        with self._lock:
            for v in self._vehicles.values():
                if v.releasing and not v.released:
                    _log.error("sys %d: hand-back to %s not confirmed before exit", v.order.sysid,
                               v.order.restore_mode)

    def __enter__(self) -> ArduPilotUplink:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # ------------------------------------------------------------------ CommandSink

    def apply(self, orders: Orders) -> None:
        with self._lock:
            self._orders = orders
            self._orders_mono_s = time.monotonic()
            self._wake.set()  # act on new orders now, not at the next tick
            for sysid, order in orders.vehicles.items():
                if order.autopilot is not Autopilot.ARDUPILOT:
                    continue
                if sysid not in self._fleet:
                    self._refuse(sysid, f"ordered to {order.kind}")
                    continue
                v = self._vehicles.get(sysid)
                if order.kind is OrderKind.LET_GO:
                    if v is not None:
                        _log.warning("sys %d: letting go (no more commands)", sysid)
                        del self._vehicles[sysid]
                    continue
                if v is None:
                    if order.kind is OrderKind.RELEASE:
                        v = _Vehicle(order)
                        self._vehicles[sysid] = v
                        self._begin_release(v, "ordered")
                        continue
                    self._vehicles[sysid] = _Vehicle(order, mode=self._modes.get(sysid))
                    continue
                if order.kind is OrderKind.COMMAND and order.plan_id != v.order.plan_id and v.abandoned \
                        and v.mode in (order.guided_mode, order.restore_mode):
                    v.abandoned = v.was_guided = False  # a new plan takes it over afresh
                v.order = order if order.kind is OrderKind.COMMAND or not v.releasing else v.order
                if order.kind is OrderKind.RELEASE and not v.releasing:
                    v.order = order
                    self._begin_release(v, "ordered")
                elif order.kind is OrderKind.COMMAND and v.releasing:
                    v.releasing = v.released = False  # commanded again (a new plan)
                    v.request = None
            for sysid, v in list(self._vehicles.items()):
                if sysid not in orders.vehicles and not v.releasing:
                    _log.warning("sys %d: no longer in the orders: handing it back", sysid)
                    self._begin_release(v, "dropped from the orders")

    # ------------------------------------------------------------------ the uplink's thread

    def _run(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception:  # a bug must not end the uplink: vehicles would fly on unwatched
                _log.exception("uplink: unexpected error")
            next_s += self._period_s
            delay = next_s - time.monotonic()
            if delay < 0:
                next_s = time.monotonic()
                delay = 0.0
            change_s = self._next_change_wall_s()
            if change_s is not None and change_s < delay:  # a plan step starts before the next tick
                next_s, delay = time.monotonic() + change_s, change_s
            if self._wake.wait(delay):  # new orders: a takeover or a new plan goes out at once
                self._wake.clear()
                next_s = time.monotonic()

    def _next_change_wall_s(self) -> float | None:
        """Wall seconds until the next setpoint of a streaming vehicle starts (None if none is due)."""
        now_s = self._clock.now_s()
        with self._lock:
            starts = [sp.t_start_s for v in self._vehicles.values()
                      if not (v.released or v.releasing or v.abandoned) for sp in v.order.setpoints
                      if sp.t_start_s > now_s]
        if not starts:
            return None
        return (min(starts) - now_s) / float(getattr(self._clock, "scale", 1.0)) + 0.001

    def _tick(self) -> None:
        now_mono = time.monotonic()
        now_s = self._clock.now_s()
        with self._lock:
            if self._orders is not None and now_mono - self._orders_mono_s > self._watchdog_s:
                # The core is late (a long cycle) or gone: a vehicle keeps flying its plan, whose setpoints
                # are time-indexed and conflict-free, and is handed back once they run out.
                for v in self._vehicles.values():
                    end = v.order.end_s
                    if not v.releasing and (end is None or now_s >= end):
                        _log.error("uplink watchdog: no orders for %.1f s and sys %d's plan is over; handing it "
                                   "back", now_mono - self._orders_mono_s, v.order.sysid)
                        self._begin_release(v, "watchdog")
            for sysid, v in list(self._vehicles.items()):
                if v.released:
                    del self._vehicles[sysid]
                    continue
                v.mode = self._modes.get(sysid, v.mode)
                if v.releasing:
                    self._drive_mode(v, v.order.restore_mode, now_mono)
                    continue
                if v.abandoned:
                    continue
                if v.mode == v.order.guided_mode:
                    v.was_guided, v.request = True, None
                elif v.was_guided or (v.mode is not None and v.mode != v.order.restore_mode):
                    # Someone else chose its mode (a pilot, a failsafe, another station): never switch it
                    # back; the core decides what happens to it.
                    v.abandoned = True
                    _log.warning("sys %d left %s for %s by itself: no more commands until the core decides",
                                 sysid, v.order.guided_mode, v.mode)
                    continue
                else:
                    self._drive_mode(v, v.order.guided_mode, now_mono)
                self._stream(v, now_s)

    def _stream(self, v: _Vehicle, now_s: float) -> None:
        sp = v.order.setpoint_at(now_s)
        north, east, yaw = (0.0, 0.0, math.nan) if sp is None else (sp.vel_north_mps, sp.vel_east_mps,
                                                                      math.radians(sp.course_deg))
        if sp is None and v.order.setpoints and now_s < v.order.setpoints[0].t_start_s:
            return  # not started yet: leave the vehicle as it is
        mask = VELOCITY_YAW_MASK | (mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE if math.isnan(yaw) else 0)
        msg = mavlink.MAVLink_set_position_target_local_ned_message(
            int(time.monotonic() * 1000) & 0xFFFFFFFF, v.order.sysid, v.order.compid, mavlink.MAV_FRAME_LOCAL_NED,
            mask, 0.0, 0.0, 0.0, north, east, 0.0, 0.0, 0.0, 0.0, 0.0 if math.isnan(yaw) else yaw, 0.0)
        self._send(v.order, msg)

    def _drive_mode(self, v: _Vehicle, mode: str, now_mono: float) -> None:
        if v.mode == mode:
            if v.releasing:
                v.released = True
                _log.info("sys %d handed back: %s", v.order.sysid, mode)
            v.request = None
            return
        req = v.request
        if req is None or req.mode != mode:
            req = v.request = _ModeRequest(mode)
        if now_mono < req.next_s:
            return
        try:
            number = custom_mode(Autopilot.ARDUPILOT, mode)
        except KeyError:
            _log.error("sys %d: no ArduCopter mode %r; cannot switch to it", v.order.sysid, mode)
            req.next_s = math.inf
            return
        req.attempts += 1
        req.next_s = now_mono + min(_BACKOFF_FIRST_S * 2 ** (req.attempts - 1), _BACKOFF_MAX_S)
        if req.attempts > 1:
            _log.info("sys %d: asking for %s again (attempt %d)", v.order.sysid, mode, req.attempts)
        msg = mavlink.MAVLink_command_long_message(
            v.order.sysid, v.order.compid, mavlink.MAV_CMD_DO_SET_MODE, req.attempts - 1,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number, 0, 0, 0, 0, 0)
        self._send(v.order, msg)

    def _begin_release(self, v: _Vehicle, why: str) -> None:
        v.releasing, v.released, v.request = True, False, None
        _log.info("sys %d: handing back to %s (%s)", v.order.sysid, v.order.restore_mode, why)

    def _send(self, order: VehicleOrder, msg: Any) -> None:
        if order.sysid not in self._fleet:
            self._refuse(order.sysid, msg.get_type())
            return
        link = self._links.link_named(order.link) if order.link else None
        if link is None:
            link = self._links.link_for(order.sysid)
        if link is None:
            self._counters.problem("command_no_link", f"sys {order.sysid}: no link carries it; "
                                   f"{msg.get_type()} not sent")
            return
        try:
            link.send(msg)
            self.sent += 1
        except LinkError as exc:
            self._counters.problem("command_send_failed", str(exc))

    def _refuse(self, sysid: int, what: str) -> None:
        self._counters.problem("command_refused", f"sys {sysid} is not in the fleet: {what} refused")

    # ------------------------------------------------------------------ what the links hear (link threads)

    def _on_packet(self, packet: LinkPacket) -> None:
        msg = packet.msg
        if msg is None:  # a position, undecoded (the links' raw_ids): nothing for the uplink
            return
        kind = msg.get_type()
        sysid = msg.get_srcSystem()
        if sysid not in self._fleet:
            return
        if kind == "HEARTBEAT" and msg.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and msg.get_srcComponent() == 1:
            mode = mode_name(Autopilot.ARDUPILOT, msg.custom_mode)
            with self._lock:
                self._modes[sysid] = mode
        elif kind == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_DO_SET_MODE:
            with self._lock:
                v = self._vehicles.get(sysid)
                if v is None or v.request is None:
                    return
                if msg.result == mavlink.MAV_RESULT_ACCEPTED:
                    v.request.acked = True
                else:
                    _log.warning("sys %d refused %s (MAV_RESULT %d)", sysid, v.request.mode, msg.result)
