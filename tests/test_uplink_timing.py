"""The ArduPilot uplink's timer: besides its fixed rate, it wakes when a plan step's setpoint starts.

At ``--time-scale 4`` a 4 Hz wall tick is a whole second of the vehicles' time, so a step would
start up to a second late (measured: it cost the 8-copter circle several metres of separation).
The wake-up is computed on the injected clock, here a hand-set one: no timing is asserted."""

from __future__ import annotations

import pytest

from adapters.links import LinkSet
from adapters.uplink import ArduPilotUplink
from gcs.counters import Counters
from gcs.orders import Autopilot, OrderKind, Orders, Setpoint, VehicleOrder

T = 1_700_000_000.0


class HandClock:
    """A clock that runs ``scale`` times the wall (as ScaledClock), set by hand."""

    def __init__(self, t: float, scale: float) -> None:
        self.t, self.scale = t, scale

    def now_s(self) -> float:
        return self.t


def order(sysid: int, *starts: float) -> VehicleOrder:
    sps = tuple(Setpoint(a, a + 6.0, 1.0, 0.0, 90.0, 1.0, k) for k, a in enumerate(starts))
    return VehicleOrder(sysid, 1, Autopilot.ARDUPILOT, OrderKind.COMMAND, "p", "AUTO", "GUIDED", sps)


@pytest.mark.parametrize("scale", [1.0, 4.0])
def test_it_wakes_when_the_next_step_starts(scale: float) -> None:
    clock = HandClock(T, scale)
    counters = Counters()
    uplink = ArduPilotUplink(LinkSet([], clock, counters), [1, 2], clock, counters)  # never started: no thread
    uplink.apply(Orders(T, {1: order(1, T + 2.0, T + 8.0), 2: order(2, T + 5.0)}))
    assert uplink._next_change_wall_s() == pytest.approx(2.0 / scale + 0.001)  # sys 1's first step, in wall s
    clock.t = T + 3.0
    assert uplink._next_change_wall_s() == pytest.approx(2.0 / scale + 0.001)  # sys 2's, at T + 5
    clock.t = T + 6.0
    assert uplink._next_change_wall_s() == pytest.approx(2.0 / scale + 0.001)  # sys 1's second, at T + 8
    clock.t = T + 9.0
    assert uplink._next_change_wall_s() is None  # every step has started


def test_a_vehicle_being_handed_back_does_not_wake_it() -> None:
    clock = HandClock(T, 4.0)
    counters = Counters()
    uplink = ArduPilotUplink(LinkSet([], clock, counters), [1], clock, counters)
    uplink.apply(Orders(T, {1: order(1, T + 2.0)}))
    uplink.apply(Orders(T, {1: VehicleOrder(1, 1, Autopilot.ARDUPILOT, OrderKind.RELEASE, "p", "AUTO")}))
    assert uplink._next_change_wall_s() is None
