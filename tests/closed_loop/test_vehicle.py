"""The kinematic bicycle: the world's pose convention, steering sign, speed maps, exact steps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datamodules.synthetic.agents import ActorState
from datamodules.synthetic.world import EGO_REAR_AXLE, ego_frame_origin
from ma2t_pl.closed_loop.vehicle import (
    VehicleParams,
    VehicleState,
    curvature,
    longitudinal_accel,
    step,
)


def test_pose_matches_the_worlds_rear_axle_convention():
    """Box centre = rear axle + EGO_REAR_AXLE along the heading, as world.ego_frame_origin."""
    centre, yaw = np.array([12.0, -3.0]), 0.7
    state = VehicleState.from_centre(centre, yaw, speed=4.0)
    world = ActorState(xy=centre[None], yaw=np.array([yaw]), speed=np.array([4.0]))
    np.testing.assert_allclose([state.x, state.y], ego_frame_origin(world))
    np.testing.assert_allclose(state.centre(), centre)
    assert np.linalg.norm(state.centre() - [state.x, state.y]) == pytest.approx(EGO_REAR_AXLE)


def test_positive_steer_turns_right():
    """CARLA's steer sign: positive steer lowers the (counter-clockwise) yaw."""
    state = VehicleState(0.0, 0.0, 0.0, 5.0)
    for _ in range(10):
        state = step(state, 0.2, 0.0, 0.0, 0.05)
    assert state.yaw < 0 and state.y < 0 and state.yaw_rate < 0


def test_constant_steer_drives_the_bicycle_circle():
    """Held steer at constant speed: a circle of radius wheelbase / tan(steer x 70 deg)."""
    params = VehicleParams(rolling_decel=0.0, drag=0.0)
    steer = -0.1  # left
    radius = params.wheelbase / math.tan(0.1 * math.radians(70.0))
    state = VehicleState(0.0, 0.0, 0.0, 5.0)
    for _ in range(400):
        state = step(state, steer, 0.0, 0.0, 0.05, params)
        # centre of the circle at (0, radius): every pose stays on it
        assert math.hypot(state.x, state.y - radius) == pytest.approx(radius, abs=1e-9)
    assert state.speed == pytest.approx(5.0)


def test_lateral_acceleration_cap():
    """Full lock at speed turns no tighter than max_lateral_accel allows."""
    params = VehicleParams()
    assert abs(curvature(1.0, 15.0, params)) == pytest.approx(params.max_lateral_accel / 15.0**2)
    assert abs(curvature(1.0, 0.5, params)) == pytest.approx(
        math.tan(math.radians(70.0)) / params.wheelbase
    )


def test_throttle_and_brake_maps():
    params = VehicleParams()
    assert longitudinal_accel(0.0, 0.75, 0.0, params) == pytest.approx(
        4.0 * 0.75 - params.rolling_decel
    )
    assert longitudinal_accel(10.0, 0.0, 1.0, params) == pytest.approx(
        -8.0 - params.rolling_decel - params.drag * 100.0
    )
    assert longitudinal_accel(0.0, 0.0, 0.0, params) == 0.0  # a standing car stays put
    assert longitudinal_accel(0.0, 0.0, 1.0, params) == 0.0  # and never reverses


def test_braking_stops_exactly_and_never_reverses():
    """Full brake from 10 m/s: stops after v^2 / 2a and the speed stays at zero."""
    params = VehicleParams(rolling_decel=0.0, drag=0.0)
    state = VehicleState(0.0, 0.0, 0.0, 10.0)
    for _ in range(40):
        state = step(state, 0.0, 0.0, 1.0, 0.05, params)
        assert state.speed >= 0.0
    assert state.speed == 0.0
    assert state.x == pytest.approx(10.0**2 / (2 * 8.0))


def test_step_length_does_not_change_the_motion():
    """Constant inputs: ten 0.01 s steps land where one 0.1 s step does."""
    a = VehicleState(1.0, 2.0, 0.3, 6.0)
    b = a
    for _ in range(10):
        a = step(a, 0.05, 0.4, 0.0, 0.01, VehicleParams(drag=0.0))
    b = step(b, 0.05, 0.4, 0.0, 0.1, VehicleParams(drag=0.0))
    np.testing.assert_allclose([a.x, a.y, a.yaw, a.speed], [b.x, b.y, b.yaw, b.speed], atol=1e-3)


def test_dt_must_be_10_hz_or_faster():
    with pytest.raises(ValueError):
        step(VehicleState(0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.2)
    with pytest.raises(ValueError):
        step(VehicleState(0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0)
