"""The controller and the bicycle together follow a plan: straight, a circle, stop and go.

Each case runs the closed loop as the simulator will: the plan comes at the model's 2 Hz, is
re-expressed in the car's current lidar frame every step (``replan_frame``), the controller and
the bicycle step at Bench2Drive's 20 Hz, and the target point is the next node of the route
downsampled as Bench2Drive's leaderboard does. The plan is an ideal planner's: six waypoints
along the reference path from the car's nearest point, spaced by a reference speed profile.
The bounds are the tracking errors these cases show, with a margin; a change to the controller
or the vehicle model that degrades tracking beyond them fails here.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ma2t_pl.closed_loop.controller import PIDController
from ma2t_pl.closed_loop.frames import replan_frame, world_to_lidar
from ma2t_pl.closed_loop.route_planner import TargetPointPlanner, downsample_route
from ma2t_pl.closed_loop.vehicle import VehicleState, step

DT = 0.05  # Bench2Drive's control step (20 Hz)
PLAN_DT = 0.5  # the model's plan period (2 Hz), also the waypoint spacing in time
CRUISE = 8.0


class Path:
    """A dense reference polyline with arc length, projection and interpolation."""

    def __init__(self, points: np.ndarray) -> None:
        self.points = points
        seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])

    def project(self, xy: np.ndarray, near: float) -> tuple[float, float]:
        """Arc length and signed lateral offset (left positive) of ``xy``, near arc ``near``."""
        d = np.linalg.norm(self.points - xy, axis=1)
        d[np.abs(self.s - near) > 10.0] = np.inf
        i = min(int(np.argmin(d)), len(self.points) - 2)
        t = self.points[i + 1] - self.points[i]
        t /= np.linalg.norm(t)
        r = xy - self.points[i]
        return float(self.s[i] + r @ t), float(t[0] * r[1] - t[1] * r[0])

    def at(self, s: np.ndarray) -> np.ndarray:
        return np.stack(
            [np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])], -1
        )


def straight(length: float = 400.0) -> Path:
    s = np.arange(0.0, length, 0.05)
    return Path(np.stack([s, np.zeros_like(s)], -1))


def circle(radius: float = 20.0, length: float = 330.0) -> Path:
    """A left-turning circle through the origin, heading +x there (more than two laps)."""
    th = np.arange(0.0, length, 0.05) / radius
    return Path(np.stack([radius * np.sin(th), radius * (1.0 - np.cos(th))], -1))


def drive(
    path: Path,
    start: VehicleState,
    seconds: float,
    plan_advance: Callable[[float, float], np.ndarray],
    use_target: bool = True,
) -> dict[str, np.ndarray]:
    """Run the loop; ``plan_advance(s, t)`` gives the six waypoints' arc lengths ahead of ``s``."""
    dense = path.at(np.arange(0.0, path.s[-1], 1.0))
    targets = TargetPointPlanner(dense[downsample_route(dense)])
    controller = PIDController()
    state, s_now = start, 0.0
    log: dict[str, list[float]] = {k: [] for k in ("t", "lat", "speed", "desired", "x")}
    every = round(PLAN_DT / DT)
    for k in range(round(seconds / DT)):
        t = k * DT
        if k % every == 0:
            plan_world = path.at(s_now + plan_advance(s_now, t))
            plan, planned_at = world_to_lidar(plan_world, state.pose), state.pose
        target = world_to_lidar(targets.step(np.array([state.x, state.y])), state.pose)
        target = target if use_target else None
        control = controller.step(replan_frame(plan, planned_at, state.pose), state.speed, target)
        state = step(state, control.steer, control.throttle, control.brake, DT)
        s_now, lat = path.project(np.array([state.x, state.y]), s_now)
        for key, value in (
            ("t", t + DT),
            ("lat", lat),
            ("speed", state.speed),
            ("desired", control.desired_speed),
            ("x", state.x),
        ):
            log[key].append(value)
    return {k: np.asarray(v) for k, v in log.items()}


def constant_speed(speed: float) -> Callable[[float, float], np.ndarray]:
    return lambda s, t: speed * PLAN_DT * np.arange(1, 7)


def test_straight_line_from_standstill_and_offset():
    """From rest, 0.5 m left of the line: after 10 s within 5 cm of it and 0.05 m/s of 8 m/s."""
    log = drive(straight(), VehicleState(0.0, 0.5, 0.0, 0.0), 30.0, constant_speed(CRUISE))
    settled = log["t"] > 10.0
    assert np.abs(log["lat"][settled]).max() < 0.05
    assert np.abs(log["speed"][settled] - CRUISE).max() < 0.05
    assert np.abs(log["lat"]).max() <= 0.5 + 1e-9  # converges without overshooting the start


def test_circle_of_radius_20_at_8_m_s():
    """A 20 m circle at 8 m/s: after 10 s within 0.35 m of it, speed within 0.1 m/s.

    The lateral error is the target point's: on a circle this tight the route's next node lies
    well round the bend, and whenever it is straighter ahead than the plan's aim point the
    controller steers at it (Bench2Drive's rule); the plan alone keeps within 0.1 m.
    """
    log = drive(circle(), VehicleState(0.0, 0.0, 0.0, CRUISE), 30.0, constant_speed(CRUISE))
    settled = log["t"] > 10.0
    assert np.abs(log["lat"][settled]).max() < 0.35
    assert abs(log["lat"][settled].mean()) < 0.1
    assert np.abs(log["speed"][settled] - CRUISE).max() < 0.1

    plan_only = drive(
        circle(), VehicleState(0.0, 0.0, 0.0, CRUISE), 30.0, constant_speed(8.0), False
    )
    assert np.abs(plan_only["lat"][plan_only["t"] > 10.0]).max() < 0.15


STOP_AT, GO_AT, BRAKE, ACCEL = 60.0, 25.0, 2.0, 1.5


def stop_and_go(s: float, t: float) -> np.ndarray:
    """Cruise, stop at a line at x = 60 m braking at 2 m/s^2, wait, go at 1.5 m/s^2 from 25 s."""
    out, ss, tt, h = [], s, t, 0.05
    for k in range(1, 7):
        while tt < t + PLAN_DT * k - 1e-9:
            if tt < GO_AT:
                v = min(CRUISE, np.sqrt(2.0 * BRAKE * max(STOP_AT - ss, 0.0)))
            else:
                v = min(CRUISE, ACCEL * (tt - GO_AT))
            ss, tt = ss + v * h, tt + h
        out.append(ss - s)
    return np.asarray(out)


def test_stop_and_go():
    """Stops short of the line (within 3 m, not past it), waits, then gets back to 8 m/s.

    Bench2Drive's desired speed is the plan's mean speed over its 3 s, so approaching a stop it
    is below the plan's current speed and the car brakes early: it stops about 2 m short, where
    the plan's mean speed falls below 0.4 m/s. Its speed stays within 1 m/s of the plan's
    desired speed throughout (RMS below 0.3 m/s).
    """
    log = drive(straight(), VehicleState(0.0, 0.0, 0.0, CRUISE), 45.0, stop_and_go)
    waiting = (log["t"] > 15.0) & (log["t"] < GO_AT - 3.0)  # before the plan sees the restart
    assert np.all(log["speed"][waiting] == 0.0)
    stop_x = log["x"][waiting][0]
    assert STOP_AT - 3.0 < stop_x < STOP_AT
    # The plan starts moving 3 s before GO_AT (its horizon); until then the line holds.
    assert log["x"][log["t"] < GO_AT - 3.0].max() < STOP_AT
    assert abs(log["speed"][-1] - CRUISE) < 0.1
    error = log["speed"] - log["desired"]
    assert np.abs(error[log["t"] > 2.0]).max() < 1.0
    assert np.sqrt(np.mean(error[log["t"] > 2.0] ** 2)) < 0.3
    assert np.abs(log["lat"]).max() < 0.01


def test_standing_plan_holds_the_car():
    """A plan of six waypoints at the origin brakes the car to a stop within 3 s and holds it."""
    controller = PIDController()
    state = VehicleState(0.0, 0.0, 0.0, 5.0)
    for _ in range(round(3.0 / DT)):
        control = controller.step(np.zeros((6, 2)), state.speed, target=np.array([0.0, 30.0]))
        assert control.brake == 1.0 and control.throttle == 0.0
        state = step(state, control.steer, control.throttle, control.brake, DT)
    assert state.speed == 0.0
