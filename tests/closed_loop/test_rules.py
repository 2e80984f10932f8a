"""Red lights run and stop signs not served, on hand-made stop lines, as Bench2Drive counts them."""

from __future__ import annotations

import numpy as np

from datamodules.synthetic.traffic_control import STOP_SIGN, TRAFFIC_LIGHT, SignalPlan, StopControl
from ma2t_pl.closed_loop.rules import RedLightTest, StopSignTest, segments_cross
from ma2t_pl.closed_loop.scoring import InfractionKind

HALF = 2.0  # half the car's length
DT = 0.05


def line(kind: str, plan: SignalPlan | None = None) -> StopControl:
    """A stop line across x = 0 from y = -3.5 to 0, for traffic driving along +x."""
    return StopControl(
        token="j0-entry",
        kind=kind,
        points=np.array([[0.0, -3.5], [0.0, 0.0]]),
        inward=np.array([1.0, 0.0]),
        junction=0,
        group=0,
        centre=np.array([15.0, 0.0]),
        plan=plan,
        head=(0.0, 0.0, 0.0, 0.0),
        pole=(0.0, 0.0),
    )


RED_FROM_START = SignalPlan((5.0, 30.0), 8.5)  # group 0: red for the first 34.5 s
GREEN_FROM_START = SignalPlan((40.0, 5.0), 0.0)  # group 0: green for the first 40 s


def drive(test, speeds, y: float = -1.75, x0: float = -30.0, yaw: float = 0.0):
    """A car centred ``y`` moving along +x from ``x0`` with the given speed per step."""
    x, events, xs = x0, [], []
    for k, v in enumerate(speeds):
        x += v * DT
        xs.append(x)
        centre = np.array([x, y])
        t = (k + 1) * DT
        if isinstance(test, RedLightTest):
            events += test.step(t, centre, yaw, HALF)
        else:
            events += test.step(t, centre, yaw, v)
    return events, np.array(xs)


def test_segments_cross():
    a, b = np.array([0.0, -1.0]), np.array([0.0, 1.0])
    assert segments_cross(np.array([-1.0, 0.0]), np.array([1.0, 0.0]), a, b)
    assert not segments_cross(np.array([0.5, 0.0]), np.array([1.0, 0.0]), a, b)
    assert segments_cross(np.array([0.0, 1.0]), np.array([0.0, 3.0]), a, b)  # touching ends


def test_driving_through_a_red_light_is_one_infraction_when_the_tail_crosses():
    test = RedLightTest([line(TRAFFIC_LIGHT, RED_FROM_START)])
    events, xs = drive(test, [8.0] * 200)
    assert [e.kind for e in events] == [InfractionKind.RED_LIGHT]
    assert events[0].other_actor == "j0-entry"
    # the tail segment (0.8 x half length behind the centre ... 1 m behind the bumper)
    # reaches the line when the centre is 0.8 x 2 m past it
    k = round(events[0].time / DT) - 1
    assert xs[k] > 0.8 * HALF - 1e-9 and xs[k - 1] < 0.8 * HALF - 1e-9


def test_a_red_light_is_not_run_by_a_car_that_stops_with_its_nose_over_the_line():
    test = RedLightTest([line(TRAFFIC_LIGHT, RED_FROM_START)])
    speeds = [8.0] * 30 + [0.0] * 100
    events, xs = drive(test, speeds, x0=-13.0)
    assert np.isclose(xs[-1], -1.0)  # the centre 1 m before the line, the bumper 1 m past it
    assert events == []


def test_green_light_and_the_other_direction_are_no_infraction():
    events, _ = drive(RedLightTest([line(TRAFFIC_LIGHT, GREEN_FROM_START)]), [8.0] * 200)
    assert events == []
    # driving the other way (against the line's traffic) over a red line
    test = RedLightTest([line(TRAFFIC_LIGHT, RED_FROM_START)])
    events, _ = drive(test, [-8.0] * 200, x0=30.0, yaw=np.pi)
    assert events == []


def test_running_a_stop_sign_without_stopping_is_one_infraction():
    events, _ = drive(StopSignTest([line(STOP_SIGN)]), [8.0] * 200)
    assert [e.kind for e in events] == [InfractionKind.STOP_SIGN]


def test_a_stop_anywhere_in_the_approach_serves_the_sign():
    # in the trigger zone (the centre 3 m before the line), 0.5 s at a standstill
    speeds = [8.0] * 67 + [0.0] * 10 + [8.0] * 100
    events, xs = drive(StopSignTest([line(STOP_SIGN)]), speeds)
    assert -4.5 < xs[66] < 0.0
    assert events == []
    # Bench2Drive counts a stop once the sign is the target, 20 m before its zone
    speeds = [8.0] * 40 + [0.0] + [8.0] * 100
    events, xs = drive(StopSignTest([line(STOP_SIGN)]), speeds)
    assert -24.5 < xs[40] < -4.5
    assert events == []
    # a car slower than 0.1 m/s for a moment has stopped; one at 0.2 m/s has not
    speeds = [8.0] * 67 + [0.2] * 20 + [8.0] * 100
    events, _ = drive(StopSignTest([line(STOP_SIGN)]), speeds)
    assert [e.kind for e in events] == [InfractionKind.STOP_SIGN]
