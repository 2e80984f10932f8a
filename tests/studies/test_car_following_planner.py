"""``studies/car_following_planner.py``: the world's corridor test and IDM, from boxes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datamodules.spec import EGO_LENGTH, PLAN_STEPS
from tests.studies.loading import load_study

STRAIGHT = np.array([[0.0, 0.0], [0.0, 10.0]])


def _box(x: float, y: float, vy: float = 0.0, w: float = 1.8, length: float = 4.0) -> np.ndarray:
    """A box heading along +y (lidar yaw pi/2) moving at ``vy``."""
    return np.array([x, y, 0.0, w, length, 1.5, np.pi / 2, 0.0, vy])


def test_a_path_is_resampled_evenly_and_continued_straight():
    script = load_study("car_following_planner")
    s, xy, heading = script.resample(np.array([[0.0, 0.0], [0.0, 5.0], [0.0, 5.0]]))
    assert np.allclose(np.diff(s), script.PATH_SPACING)
    assert s[-1] > 5.0 + script.PATH_EXTENSION - 1.0  # the repeat dropped, then extended
    assert np.allclose(xy[:, 0], 0.0) and np.allclose(xy[:, 1], s)
    assert np.allclose(heading, np.pi / 2)
    with pytest.raises(ValueError, match="two distinct points"):
        script.resample(np.array([[0.0, 0.0], [0.0, 0.0]]))


def test_the_corridor_holds_what_is_ahead_in_the_lane_and_nothing_else():
    script = load_study("car_following_planner")
    path = script.resample(STRAIGHT)
    front = EGO_LENGTH / 2
    gap, speed = script.corridor_obstacle(path, np.stack([_box(0.3, 20.0, vy=4.0)]), speed=10.0)
    expected = 20.0 - script.EGO_CENTRE_AHEAD - front - 2.0  # centre -> its rear bumper
    assert gap == pytest.approx(expected, abs=script.PATH_SPACING)
    assert speed == pytest.approx(4.0)
    for outside in (_box(3.5, 20.0), _box(0.0, -8.0), _box(0.0, 45.0)):  # beside, behind, far
        assert script.corridor_obstacle(path, outside[None], speed=10.0) == (np.inf, 0.0)
    near_first = np.stack([_box(0.0, 30.0), _box(-0.5, 15.0, vy=2.0)])
    assert script.corridor_obstacle(path, near_first, speed=10.0)[1] == pytest.approx(2.0)


def test_on_a_clear_road_at_a_steady_speed_the_rule_keeps_it():
    script = load_study("car_following_planner")
    plan = script.follow(script.resample(STRAIGHT), 8.0, 0.0, np.inf, 0.0)
    t = np.arange(1, PLAN_STEPS + 1) / 2
    assert plan.shape == (PLAN_STEPS, 2)
    assert np.allclose(plan[:, 0], 0.0) and np.allclose(plan[:, 1], 8.0 * t)


def test_behind_a_standing_obstacle_the_rule_stops_short_of_it():
    script = load_study("car_following_planner")
    path = script.resample(STRAIGHT)
    gap, lead = script.corridor_obstacle(path, _box(0.0, 25.0)[None], speed=8.0)
    plan = script.follow(path, 8.0, 0.0, gap, lead)
    assert np.all(np.diff(plan[:, 1]) >= 0)
    assert plan[-1, 1] < gap  # it never closes the free gap
    free = script.follow(path, 8.0, 0.0, np.inf, 0.0)
    assert plan[-1, 1] < free[-1, 1] - 5.0


def test_plans_come_for_every_sample_and_a_wrong_path_kind_is_named():
    script = load_study("car_following_planner")
    n = 3
    data = {
        "ego_status": torch.tensor(
            [[8.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [6.0, 0.5, 0.3, 0.05]]
        ),
        "gt_boxes": torch.from_numpy(np.stack([np.stack([_box(0.0, 20.0)] * 2)] * n)).float(),
        "agent_mask": torch.tensor([[True, False]] * n),
        "ego_fut_traj": torch.cumsum(torch.tensor([0.0, 3.0]).expand(n, PLAN_STEPS, 2), dim=1),
        "ego_fut_mask": torch.ones(n, PLAN_STEPS),
    }
    for kind in ("arc", "true_path"):
        plans = script.car_following_plans(data, kind)
        assert plans.shape == (n, PLAN_STEPS, 2) and torch.isfinite(plans).all()
    along_target = script.car_following_plans(data, "planned", data["ego_fut_traj"])
    assert torch.equal(along_target, script.car_following_plans(data, "true_path"))
    with pytest.raises(ValueError, match="path_kind"):
        script.car_following_plans(data, "route")
    with pytest.raises(ValueError, match="planned"):
        script.car_following_plans(data, "arc", data["ego_fut_traj"])


def test_a_plan_moved_onto_the_true_path_keeps_its_distances_and_loses_its_geometry():
    script = load_study("car_following_planner")
    target = torch.tensor(
        [[[0.0, 2.0], [0.0, 4.0], [1.0, 5.0], [2.0, 5.0], [3.0, 5.0], [4.0, 5.0]]]
    )
    data = {"ego_fut_traj": target, "ego_fut_mask": torch.ones(1, PLAN_STEPS)}
    straight = torch.stack([torch.zeros(PLAN_STEPS), torch.arange(1.0, 7.0)], dim=1)[None]
    moved = script.along_true_path(straight, data)[0].numpy()
    path_length = 4.0 + np.sqrt(2.0)  # up 4 m, then the diagonal to (1, 5)
    assert np.allclose(moved[:4], [[0, 1], [0, 2], [0, 3], [0, 4]])
    assert np.allclose(moved[4], [np.sqrt(0.5), 4.0 + np.sqrt(0.5)])  # 1 m along the diagonal
    assert np.allclose(moved[5], [1.0 + 6.0 - path_length, 5.0])  # on along the last leg
