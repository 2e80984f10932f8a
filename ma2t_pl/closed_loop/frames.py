"""The frames a plan can be written in, and the conversions between them.

The closed loop moves points between three frames, and a sign slip between them makes a planner
steer the wrong way, so every conversion lives here:

* **lidar frame**: x right, y forward, origin at the lidar, 0.94 m ahead of the rear axle
  (``datamodules/spec.py``, ``datamodules/synthetic/rig.py``'s ``LIDAR_TRANSLATION``). Our models
  plan in it (``ego_fut_traj``), and it is also the frame Bench2Drive's
  ``team_code/pid_controller.py`` reads: its UniAD and VAD agents pass ``sdc_traj`` /
  ``ego_fut_preds`` in their lidar frame (``lidar2ego`` maps lidar x to ego -y and lidar y to ego
  x), and the controller's steering angle ``pi/2 - atan2(y, x)`` is zero straight ahead along +y. So
  a plan from our models goes to the controller unchanged.
* **ego frame**: x forward, y left (nuScenes ``ego_pose``), here with the lidar's origin: the
  conversions only rotate, so the pose they take is the lidar origin's.
* **world frame**: the simulator's x, y, yaw counter-clockwise from +x. A pose is a frame
  origin's world position and the ego's heading; for plans the lidar origin
  (``ClosedLoop.lidar_pose``), not the rear axle (``datamodules/synthetic/world.py``'s
  ``ego_frame_origin``).

Points are arrays ``[..., 2]``; a pose is ``(x, y, yaw)``.
"""

from __future__ import annotations

import numpy as np

Pose = tuple[float, float, float]  # a frame origin's world x, y (m) and the ego's yaw (rad)


def ego_to_lidar(points: np.ndarray) -> np.ndarray:
    """Ego frame (x forward, y left) -> lidar frame (x right, y forward): ``(-y, x)``."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([-p[..., 1], p[..., 0]], axis=-1)


def lidar_to_ego(points: np.ndarray) -> np.ndarray:
    """Lidar frame (x right, y forward) -> ego frame (x forward, y left): ``(y, -x)``."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 1], -p[..., 0]], axis=-1)


def world_to_ego(points: np.ndarray, pose: Pose) -> np.ndarray:
    """World points -> the ego frame of ``pose`` (its origin and heading)."""
    x, y, yaw = pose
    d = np.asarray(points, dtype=np.float64) - np.array([x, y])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def ego_to_world(points: np.ndarray, pose: Pose) -> np.ndarray:
    """Points in the ego frame of ``pose`` -> world points."""
    x, y, yaw = pose
    p = np.asarray(points, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([x + c * p[..., 0] - s * p[..., 1], y + s * p[..., 0] + c * p[..., 1]], axis=-1)


def world_to_lidar(points: np.ndarray, pose: Pose) -> np.ndarray:
    """World points -> the lidar frame of ``pose``: what a plan or a target point is given in."""
    return ego_to_lidar(world_to_ego(points, pose))


def lidar_to_world(points: np.ndarray, pose: Pose) -> np.ndarray:
    """Points in the lidar frame of ``pose`` -> world points."""
    return ego_to_world(lidar_to_ego(points), pose)


def replan_frame(plan: np.ndarray, planned_at: Pose, now: Pose) -> np.ndarray:
    """A plan made at pose ``planned_at`` re-expressed in the lidar frame of pose ``now``.

    The model plans at the keyframe rate (2 Hz) while the controller runs every simulator step;
    Bench2Drive replans at every controller step, so between keyframes the last plan must stay
    fixed in the world and be seen from where the car is now, not dragged along with the car.
    """
    return world_to_lidar(lidar_to_world(plan, planned_at), now)
