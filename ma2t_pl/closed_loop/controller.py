"""Bench2Drive's PID controller: a planned trajectory -> steer, throttle, brake.

Bench2Drive's UniAD and VAD agents do not drive their trajectory themselves: every step they hand
it to ``PIDController.control_pid`` (``Bench2DriveZoo/team_code/pid_controller.py``), and the
closed-loop scores are scores of that pair. A closed loop that followed the plan some other way
would score a different driver, so this module follows that file step for step:

* **Plan**: the planner's waypoints, ``[T, 2]``, ``T >= 2`` (our models give ``PLAN_STEPS = 6``),
  spaced ``waypoint_dt = 0.5 s`` apart in time, the first one 0.5 s ahead (the car's own
  position is not a waypoint), in the **lidar frame, x right, y forward** (our
  ``ego_fut_traj``; Bench2Drive's agents pass their lidar-frame ``sdc_traj`` too). A plan in the
  ego frame (x forward, y left) goes through :func:`~ma2t_pl.closed_loop.frames.ego_to_lidar`
  first.
* **Desired speed**: ``sum_i |w[i+1] - w[i]| / waypoint_dt / (T - 1)`` over all consecutive
  pairs of the plan's waypoints, i.e. twice their mean spacing.
* **Aim**: the waypoint ``w[i]`` whose pair midpoint ``(w[i] + w[i+1]) / 2`` lies nearest to
  ``aim_dist = 4 m`` from the origin (Bench2Drive keeps ``w[i]``, not the midpoint).
* **Angle**: ``(90 - degrees(atan2(y, x))) / 90`` of the aim point: 0 straight ahead, +1 at 90
  degrees to the right. With a target point (the route's next node,
  :mod:`~ma2t_pl.closed_loop.route_planner`), the target's angle replaces the aim's when it is
  smaller, or when it differs from the plan's last segment by more than ``angle_thresh`` and the
  target is less than ``dist_thresh`` ahead.
* **Steer** = turn PID(angle), clipped to [-1, 1]; positive steers right, as CARLA's.
* **Brake** = 1 when the desired speed is below ``brake_speed`` or the speed is more than
  ``brake_ratio`` times it, else 0.
* **Throttle** = speed PID(clip(desired - speed, 0, clip_delta)), clipped to
  [0, max_throttle], and 0 when braking.

The PIDs are Bench2Drive's: the integral term is the mean of the last ``window`` errors (the
window starts full of zeros), the derivative the difference of the last two, both per call, not
per second. Their gains therefore assume one call per Bench2Drive step (20 Hz); call
:meth:`PIDController.step` once per simulator step at that rate to drive as Bench2Drive does.
"""

from __future__ import annotations

import copy
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from datamodules.spec import PLAN_DT


@dataclass(frozen=True)
class PIDGains:
    """One PID's gains and the length of its error window (Bench2Drive's ``K_P, K_I, K_D, n``)."""

    kp: float
    ki: float
    kd: float
    window: int = 40


class PID:
    """Bench2Drive's ``PID``: integral = window mean, derivative = last difference, per call."""

    def __init__(self, gains: PIDGains) -> None:
        if gains.window < 2:
            raise ValueError(f"a PID window needs at least 2 errors, got {gains.window}")
        self.gains = gains
        self._window: deque[float] = deque([0.0] * gains.window, maxlen=gains.window)

    def step(self, error: float) -> float:
        """Push ``error`` into the window and return ``kp e + ki mean(window) + kd (e - e_prev)``."""
        self._window.append(float(error))
        integral = float(np.mean(self._window))
        derivative = self._window[-1] - self._window[-2]
        g = self.gains
        return g.kp * float(error) + g.ki * integral + g.kd * derivative

    def reset(self) -> None:
        """Forget every error: the window full of zeros again, as at construction."""
        self._window = deque([0.0] * self.gains.window, maxlen=self.gains.window)

    @property
    def errors(self) -> tuple[float, ...]:
        """The window, oldest first: the PID's whole state."""
        return tuple(self._window)


@dataclass(frozen=True)
class ControllerConfig:
    """Bench2Drive's ``PIDController`` defaults; ``max_speed`` is its UniAD agent's cap."""

    turn: PIDGains = field(default_factory=lambda: PIDGains(0.75, 0.75, 0.3, 40))
    speed: PIDGains = field(default_factory=lambda: PIDGains(5.0, 0.5, 1.0, 40))
    max_throttle: float = 0.75
    brake_speed: float = 0.4  # m/s: a plan slower than this means stop
    brake_ratio: float = 1.1  # brake when the speed exceeds the desired speed by this factor
    clip_delta: float = 0.25  # m/s: the most speed error the speed PID is shown
    aim_dist: float = 4.0  # m
    angle_thresh: float = 0.3  # in units of 90 degrees
    dist_thresh: float = 10.0  # m ahead (lidar y) within which a deviating target is trusted
    waypoint_dt: float = PLAN_DT  # s between the plan's waypoints (0.5)
    # Bench2Drive's UniAD agent zeroes the throttle above 5 m/s (uniad_b2d_agent.py, run_step);
    # its VAD agent does not. None: no cap, as the VAD agent.
    max_speed: float | None = None

    def __post_init__(self) -> None:
        if self.brake_speed <= 0 or self.waypoint_dt <= 0:
            # brake_speed > 0 keeps speed / desired_speed defined: a plan slower than it brakes.
            raise ValueError("brake_speed and waypoint_dt must be positive")

    def brakes(self, desired: np.ndarray | float, speed: np.ndarray | float) -> np.ndarray:
        """Bench2Drive's brake rule: the desired speed below ``brake_speed``, or the speed more
        than ``brake_ratio`` times it (elementwise for arrays)."""
        desired, speed = np.asarray(desired), np.asarray(speed)
        return (desired < self.brake_speed) | (speed > self.brake_ratio * desired)


@dataclass(frozen=True)
class Control:
    """One control command, CARLA's ranges, and why the controller chose it."""

    steer: float  # [-1, 1], positive to the right
    throttle: float  # [0, max_throttle]
    brake: float  # 0.0 or 1.0
    desired_speed: float  # m/s, read from the plan
    aim: tuple[float, float]  # the aim waypoint, lidar frame
    angle: float  # the steering angle error fed to the turn PID, units of 90 degrees
    used_target: bool  # whether the target point replaced the aim point


def heading_angle(point: np.ndarray) -> float:
    """Bench2Drive's angle of a lidar-frame point: ``(90 - degrees(atan2(y, x))) / 90``.

    0 straight ahead (+y), +1 at 90 degrees to the right (+x), -1 to the left; a point behind the
    car gives more than 1 in size (the steer clip takes care of it), and ``(0, 0)`` gives 1.
    """
    return float(np.degrees(np.pi / 2 - np.arctan2(point[1], point[0])) / 90.0)


def desired_speed(plan: np.ndarray, waypoint_dt: float = PLAN_DT) -> float:
    """The plan's mean speed over its consecutive waypoint pairs (Bench2Drive's ``desired_speed``)."""
    steps = np.linalg.norm(np.diff(plan, axis=0), axis=-1)
    return float(np.sum(steps / waypoint_dt / len(steps)))


def aim_point(plan: np.ndarray, aim_dist: float = 4.0) -> np.ndarray:
    """The waypoint ``w[i]`` whose pair midpoint with ``w[i+1]`` is nearest ``aim_dist`` away.

    Bench2Drive's loop, with its ties: the first pair wins a tie, and the aim is ``w[0]`` when no
    midpoint beats its starting distance of 1e5 m.
    """
    best_norm, aim = 1e5, plan[0]
    for i in range(len(plan) - 1):
        norm = float(np.linalg.norm((plan[i + 1] + plan[i]) / 2.0))
        if abs(aim_dist - best_norm) > abs(aim_dist - norm):
            aim, best_norm = plan[i], norm
    return aim


class PIDController:
    """Bench2Drive's ``PIDController`` with resettable, copyable state (its two PID windows).

    One instance per driven car; :meth:`reset` at the start of a route, :meth:`copy` to branch a
    rollout (the copy's windows are independent of the original's).
    """

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        self.turn = PID(self.config.turn)
        self.speed = PID(self.config.speed)

    def reset(self) -> None:
        """Empty both PID windows."""
        self.turn.reset()
        self.speed.reset()

    def copy(self) -> PIDController:
        """An independent controller in the same state."""
        return copy.deepcopy(self)

    def step(self, plan: np.ndarray, speed: float, target: np.ndarray | None = None) -> Control:
        """One control command for ``plan`` (lidar frame, ``[T, 2]``) at forward ``speed`` (m/s).

        ``target``: the route's next node in the lidar frame, as Bench2Drive's agents pass it
        (``local_command_xy``); without it the aim point alone steers.
        """
        cfg = self.config
        plan = np.asarray(plan, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[1] != 2 or plan.shape[0] < 2:
            raise ValueError(f"a plan is [T >= 2, 2] lidar-frame waypoints, got {plan.shape}")
        speed = float(speed)

        want = desired_speed(plan, cfg.waypoint_dt)
        aim = aim_point(plan, cfg.aim_dist)
        angle = heading_angle(aim)
        use_target = False
        if target is not None:
            target = np.asarray(target, dtype=np.float64)
            angle_last = heading_angle(plan[-1] - plan[-2])
            angle_target = heading_angle(target)
            use_target = abs(angle_target) < abs(angle) or (
                abs(angle_target - angle_last) > cfg.angle_thresh and target[1] < cfg.dist_thresh
            )
            if use_target:
                angle = angle_target

        steer = float(np.clip(self.turn.step(angle), -1.0, 1.0))
        brake = bool(cfg.brakes(want, speed))
        delta = float(np.clip(want - speed, 0.0, cfg.clip_delta))
        throttle = float(np.clip(self.speed.step(delta), 0.0, cfg.max_throttle))
        if brake or (cfg.max_speed is not None and speed > cfg.max_speed):
            throttle = 0.0
        return Control(
            steer=steer,
            throttle=throttle,
            brake=1.0 if brake else 0.0,
            desired_speed=want,
            aim=(float(aim[0]), float(aim[1])),
            angle=angle,
            used_target=bool(use_target),
        )
