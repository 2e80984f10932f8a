"""A kinematic bicycle: the ego's motion under steer, throttle and brake.

CARLA moves Bench2Drive's ego with a full physics engine; here the ego needs only to go where its
controls send it, deterministically and cheaply, so a kinematic bicycle stands in for it:

* **Reference point**: the rear axle, the origin of the ego and lidar frames
  (``datamodules/synthetic/world.py``: the box centre is ``EGO_REAR_AXLE`` ahead of it along the
  heading, :meth:`VehicleState.centre`), so a pose is directly the frame the model plans in.
* **Steering**: front-wheel angle ``delta = -steer * max_steer_deg`` (CARLA's steer is positive
  to the right, our yaw counter-clockwise), curvature ``tan(delta) / wheelbase``, capped so that
  ``speed^2 * curvature`` stays within ``max_lateral_accel``: a kinematic model has no tyres, and
  without a cap a full-lock command at speed would turn on the spot (CARLA reduces the steering
  angle with speed through its steering curve for the same reason).
* **Longitudinal**: ``accel = throttle_accel * throttle - brake_decel * brake - rolling_decel -
  drag * speed^2``; the resistances only slow a moving car, and the speed never goes negative (no
  reverse gear: brake and resistances stop the car and hold it).
* **Integration**: the speed changes linearly over a step, the distance is its exact integral
  (stopping part-way when the speed reaches zero) and the car moves along the exact arc of the
  step's curvature, so the result is exact for inputs held constant over a step and does not
  depend on the step length beyond that.

The simulator steps it at 10 Hz or more (``dt <= 0.1 s``); Bench2Drive's controller runs at
20 Hz (``dt = 0.05``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from datamodules.synthetic.world import EGO_REAR_AXLE

MAX_DT = 0.1  # s: 10 Hz, the slowest step the closed loop may take


@dataclass(frozen=True)
class VehicleParams:
    """The ego's geometry and its throttle and brake maps (m, degrees, m/s^2)."""

    wheelbase: float = 2.6  # nuScenes' Renault Zoe; twice EGO_REAR_AXLE
    rear_axle_to_centre: float = EGO_REAR_AXLE
    max_steer_deg: float = 70.0  # front wheel angle at steer = 1 (CARLA's default vehicles)
    max_lateral_accel: float = 8.0  # curvature cap at speed
    throttle_accel: float = 4.0  # acceleration per unit throttle (3 m/s^2 at Bench2Drive's 0.75)
    brake_decel: float = 8.0  # deceleration at brake = 1
    rolling_decel: float = 0.3  # coasting deceleration at any speed (rolling, engine)
    drag: float = 0.0015  # 1/m: aerodynamic deceleration per (m/s)^2


@dataclass(frozen=True)
class VehicleState:
    """The rear axle's world position and heading, the forward speed, and the last step's rates."""

    x: float
    y: float
    yaw: float  # rad, counter-clockwise from world +x
    speed: float = 0.0  # m/s, never negative
    accel: float = 0.0  # m/s^2 along the heading over the last step
    yaw_rate: float = 0.0  # rad/s over the last step

    @property
    def pose(self) -> tuple[float, float, float]:
        """``(x, y, yaw)`` of the rear axle: the ego and lidar frames' origin and heading."""
        return (self.x, self.y, self.yaw)

    def centre(self, rear_axle_to_centre: float = EGO_REAR_AXLE) -> np.ndarray:
        """The box centre in world x, y: the rear axle moved forward along the heading."""
        return np.array(
            [
                self.x + rear_axle_to_centre * math.cos(self.yaw),
                self.y + rear_axle_to_centre * math.sin(self.yaw),
            ]
        )

    @classmethod
    def from_centre(
        cls,
        centre: np.ndarray,
        yaw: float,
        speed: float = 0.0,
        rear_axle_to_centre: float = EGO_REAR_AXLE,
    ) -> VehicleState:
        """The state whose box centre is ``centre``: ``world.ego_frame_origin``'s conversion."""
        return cls(
            x=float(centre[0]) - rear_axle_to_centre * math.cos(yaw),
            y=float(centre[1]) - rear_axle_to_centre * math.sin(yaw),
            yaw=float(yaw),
            speed=float(speed),
        )


def curvature(steer: float, speed: float, params: VehicleParams) -> float:
    """Path curvature (1/m, positive to the left) for ``steer`` at ``speed``."""
    delta = -float(np.clip(steer, -1.0, 1.0)) * math.radians(params.max_steer_deg)
    k = math.tan(delta) / params.wheelbase
    if speed > 0.0 and params.max_lateral_accel > 0.0:
        cap = params.max_lateral_accel / speed**2
        k = max(-cap, min(cap, k))
    return k


def longitudinal_accel(speed: float, throttle: float, brake: float, params: VehicleParams) -> float:
    """Acceleration (m/s^2) from the throttle and brake maps at ``speed``, before the stop clamp."""
    throttle = float(np.clip(throttle, 0.0, 1.0))
    brake = float(np.clip(brake, 0.0, 1.0))
    drive = params.throttle_accel * throttle - params.brake_decel * brake
    resist = params.rolling_decel + params.drag * speed**2
    if speed <= 0.0:
        # A standing car: resistances and brake hold it, only net drive moves it.
        return max(drive - resist, 0.0)
    return drive - resist


def step(
    state: VehicleState,
    steer: float,
    throttle: float,
    brake: float,
    dt: float,
    params: VehicleParams | None = None,
) -> VehicleState:
    """The state ``dt`` seconds later under constant ``steer`` [-1, 1], ``throttle``, ``brake``."""
    if not 0.0 < dt <= MAX_DT + 1e-12:
        raise ValueError(f"dt must be in (0, {MAX_DT}] s (10 Hz or more), got {dt}")
    params = params or VehicleParams()
    v0 = max(float(state.speed), 0.0)
    a = longitudinal_accel(v0, throttle, brake, params)
    v1 = v0 + a * dt
    if v1 < 0.0:  # stops within the step
        distance, v1 = v0 * v0 / (2.0 * -a), 0.0
    else:
        distance = 0.5 * (v0 + v1) * dt
    k = curvature(steer, 0.5 * (v0 + v1) if v1 > 0 else v0, params)
    dyaw = k * distance
    if abs(dyaw) < 1e-9:
        dx = distance * math.cos(state.yaw + 0.5 * dyaw)
        dy = distance * math.sin(state.yaw + 0.5 * dyaw)
    else:
        dx = (math.sin(state.yaw + dyaw) - math.sin(state.yaw)) / k
        dy = (math.cos(state.yaw) - math.cos(state.yaw + dyaw)) / k
    yaw = math.atan2(math.sin(state.yaw + dyaw), math.cos(state.yaw + dyaw))
    return replace(
        state,
        x=state.x + dx,
        y=state.y + dy,
        yaw=yaw,
        speed=v1,
        accel=(v1 - v0) / dt,
        yaw_rate=dyaw / dt,
    )
