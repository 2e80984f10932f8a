"""Frame conversions: lidar (x right, y forward), ego (x forward, y left), world."""

from __future__ import annotations

import numpy as np

from ma2t_pl.closed_loop.frames import (
    ego_to_lidar,
    ego_to_world,
    lidar_to_ego,
    lidar_to_world,
    replan_frame,
    world_to_ego,
    world_to_lidar,
)


def test_ego_and_lidar_axes():
    """Ahead is ego +x and lidar +y; left is ego +y and lidar -x."""
    np.testing.assert_allclose(ego_to_lidar(np.array([5.0, 0.0])), [0.0, 5.0])
    np.testing.assert_allclose(ego_to_lidar(np.array([0.0, 2.0])), [-2.0, 0.0])
    pts = np.random.default_rng(0).normal(size=(7, 2))
    np.testing.assert_allclose(lidar_to_ego(ego_to_lidar(pts)), pts)


def test_world_round_trips_and_heading():
    pose = (10.0, -4.0, np.pi / 2)  # facing world +y
    np.testing.assert_allclose(world_to_lidar(np.array([10.0, 1.0]), pose), [0.0, 5.0], atol=1e-12)
    np.testing.assert_allclose(world_to_ego(np.array([9.0, -4.0]), pose), [0.0, 1.0], atol=1e-12)
    pts = np.random.default_rng(1).normal(size=(3, 6, 2))
    np.testing.assert_allclose(lidar_to_world(world_to_lidar(pts, pose), pose), pts)
    np.testing.assert_allclose(ego_to_world(world_to_ego(pts, pose), pose), pts)


def test_replan_frame_keeps_the_plan_fixed_in_the_world():
    plan = np.stack([np.zeros(6), 4.0 * np.arange(1, 7)], -1)
    then, now = (0.0, 0.0, 0.0), (2.0, 0.5, 0.1)
    moved = replan_frame(plan, then, now)
    np.testing.assert_allclose(lidar_to_world(moved, now), lidar_to_world(plan, then), atol=1e-12)
