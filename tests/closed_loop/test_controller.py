"""Bench2Drive's PID controller, step by step against its ``team_code/pid_controller.py``."""

from __future__ import annotations

import numpy as np
import pytest

from ma2t_pl.closed_loop.controller import (
    PID,
    ControllerConfig,
    PIDController,
    PIDGains,
    aim_point,
    desired_speed,
    heading_angle,
)
from ma2t_pl.closed_loop.frames import ego_to_lidar


def straight_plan(speed: float, lateral: float = 0.0) -> np.ndarray:
    """Six lidar-frame waypoints 0.5 s apart straight ahead at ``speed``, ``lateral`` m right."""
    return np.stack([np.full(6, lateral), speed * 0.5 * np.arange(1, 7)], -1)


def test_pid_is_bench2drives():
    """Integral = mean of a zero-primed window of n errors, derivative = last difference."""
    pid = PID(PIDGains(kp=2.0, ki=3.0, kd=5.0, window=4))
    assert pid.step(1.0) == pytest.approx(2.0 * 1.0 + 3.0 * (1.0 / 4) + 5.0 * (1.0 - 0.0))
    assert pid.step(3.0) == pytest.approx(2.0 * 3.0 + 3.0 * (4.0 / 4) + 5.0 * (3.0 - 1.0))
    for e in (1.0, 1.0, 1.0, 1.0):
        pid.step(e)
    assert pid.errors == (1.0, 1.0, 1.0, 1.0)  # the window forgets beyond n
    pid.reset()
    assert pid.errors == (0.0, 0.0, 0.0, 0.0)


def test_desired_speed_and_aim():
    """Desired speed: twice the mean spacing of consecutive waypoints; aim: nearest 4 m midpoint."""
    plan = straight_plan(8.0)  # waypoints at 4, 8, ... 24 m
    assert desired_speed(plan) == pytest.approx(8.0)
    # midpoints at 6, 10, ... m: the first pair's (6 m) is nearest 4 m, so the aim is w[0]
    np.testing.assert_allclose(aim_point(plan), [0.0, 4.0])
    slow = straight_plan(2.0)  # waypoints 1 m apart: midpoints 1.5, 2.5, 3.5, 4.5, 5.5
    np.testing.assert_allclose(aim_point(slow), [0.0, 3.0])  # 3.5 ties 4.5; the first wins
    uneven = np.array([[0.0, 1.0], [0.0, 2.0], [0.0, 5.0]])
    assert desired_speed(uneven) == pytest.approx((1.0 + 3.0) / 0.5 / 2)


def test_heading_angle_convention():
    """0 straight ahead (+y), +1 at 90 degrees right (+x), -1 left: CARLA's steer sign."""
    assert heading_angle(np.array([0.0, 5.0])) == pytest.approx(0.0)
    assert heading_angle(np.array([5.0, 0.0])) == pytest.approx(1.0)
    assert heading_angle(np.array([-5.0, 0.0])) == pytest.approx(-1.0)
    assert heading_angle(np.array([5.0, 5.0])) == pytest.approx(0.5)


def test_steers_towards_the_plan():
    """A plan to the right steers right (positive), to the left left; an ego-frame plan converts."""
    right = PIDController().step(straight_plan(8.0, lateral=1.0), 8.0)
    left = PIDController().step(straight_plan(8.0, lateral=-1.0), 8.0)
    assert right.steer > 0 > left.steer
    assert right.steer == pytest.approx(-left.steer)
    ego_plan = np.stack([8.0 * 0.5 * np.arange(1, 7), np.full(6, 1.0)], -1)  # 1 m left, ego frame
    converted = PIDController().step(ego_to_lidar(ego_plan), 8.0)
    assert converted.steer == pytest.approx(left.steer)


def test_steer_matches_bench2drive_numbers():
    """First step on a fresh controller: steer = 0.75 a + 0.75 a / 40 + 0.3 a, a the aim angle."""
    plan = straight_plan(8.0, lateral=1.0)
    a = np.degrees(np.pi / 2 - np.arctan2(4.0, 1.0)) / 90  # aim w[0] = (1, 4)
    control = PIDController().step(plan, 7.9)
    assert control.angle == pytest.approx(a)
    assert control.steer == pytest.approx(0.75 * a + 0.75 * a / 40 + 0.3 * a)
    delta = 8.0 - 7.9  # within the 0.25 clip
    assert control.throttle == pytest.approx(5.0 * delta + 0.5 * delta / 40 + 1.0 * delta)
    assert PIDController().step(plan, 7.0).throttle == 0.75  # 5 x 0.25 + ... clipped


def test_outputs_in_carla_ranges():
    """steer in [-1, 1], throttle in [0, 0.75], brake in {0, 1}, whatever the plan."""
    rng = np.random.default_rng(0)
    controller = PIDController()
    for _ in range(200):
        plan = np.cumsum(rng.normal(0.0, 3.0, size=(6, 2)), axis=0)
        c = controller.step(plan, float(rng.uniform(0, 15)), rng.normal(0, 20, size=2))
        assert -1.0 <= c.steer <= 1.0
        assert 0.0 <= c.throttle <= 0.75
        assert c.brake in (0.0, 1.0)
        assert c.throttle == 0.0 or c.brake == 0.0


def test_brakes_when_the_plan_stands_still():
    """All waypoints at the car, or a plan slower than 0.4 m/s: brake 1, throttle 0."""
    for plan in (np.zeros((6, 2)), straight_plan(0.3)):
        for speed in (0.0, 3.0, 10.0):
            c = PIDController().step(plan, speed)
            assert c.brake == 1.0 and c.throttle == 0.0


def test_brakes_above_1_1_times_the_desired_speed():
    assert PIDController().step(straight_plan(8.0), 8.0 * 1.1 + 0.01).brake == 1.0
    controller = PIDController()
    for _ in range(5):
        controller.step(straight_plan(8.0), 7.0)
    # Between 1 and 1.1 times no brake: the speed PID sees 0 error; the drop of the error
    # zeroes the throttle once, then the window's mean of past errors pushes a little.
    first = controller.step(straight_plan(8.0), 8.0 * 1.1 - 0.01)
    second = controller.step(straight_plan(8.0), 8.0 * 1.1 - 0.01)
    assert first.brake == second.brake == 0.0
    assert first.throttle == 0.0
    assert second.throttle == pytest.approx(0.5 * 5 * 0.25 / 40)


def test_target_point_rule():
    """The target replaces the aim when straighter, or when it deviates from the plan's end
    direction by more than 0.3 and is less than 10 m ahead."""
    plan = straight_plan(8.0, lateral=1.0)
    assert PIDController().step(plan, 8.0, np.array([0.0, 30.0])).used_target  # straighter
    assert not PIDController().step(plan, 8.0, np.array([20.0, 30.0])).used_target
    sharp = PIDController().step(plan, 8.0, np.array([-8.0, 5.0]))  # a turn close ahead
    assert sharp.used_target and sharp.steer < 0


def test_reset_and_copy():
    """A copy drives on independently; a reset controller answers as a new one."""
    plan = straight_plan(6.0, lateral=0.8)
    controller = PIDController()
    for _ in range(10):
        controller.step(plan, 5.0)
    twin = controller.copy()
    assert twin.step(plan, 5.0) == controller.step(plan, 5.0)
    twin.step(plan, 5.0)
    assert twin.turn.errors != controller.turn.errors
    controller.reset()
    assert controller.step(plan, 5.0) == PIDController().step(plan, 5.0)


def test_uniad_speed_cap():
    """Bench2Drive's UniAD agent zeroes the throttle above 5 m/s; off by default (VAD agent)."""
    plan = straight_plan(8.0)
    assert PIDController().step(plan, 5.5).throttle > 0.0
    assert PIDController(ControllerConfig(max_speed=5.0)).step(plan, 5.5).throttle == 0.0


def test_rejects_a_malformed_plan():
    with pytest.raises(ValueError):
        PIDController().step(np.zeros((1, 2)), 0.0)
    with pytest.raises(ValueError):
        PIDController().step(np.zeros((6, 3)), 0.0)
