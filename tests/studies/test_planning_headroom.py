"""``studies/planning_headroom.py``: the privileged inputs are what they claim to be."""

from __future__ import annotations

import pytest
import torch

from tests.studies.loading import load_study
from tests.test_baselines import _planning_data


def _boxes(rows: list[tuple[float, float, float]]) -> torch.Tensor:
    """One sample's boxes from (x, y, vy) rows, lidar frame (x right, y forward)."""
    boxes = torch.zeros(1, len(rows), 9)
    for i, (x, y, vy) in enumerate(rows):
        boxes[0, i, 0], boxes[0, i, 1], boxes[0, i, 8] = x, y, vy
    return boxes


def test_lead_is_the_nearest_agent_in_the_corridor_ahead():
    script = load_study("planning_headroom")
    # behind the ego, beside the lane, padding (masked) nearest of all, then two in the lane
    boxes = _boxes([(0.0, -5.0, 1.0), (3.0, 4.0, 1.0), (0.0, 2.0, 9.0), (1.0, 30.0, 5.0),
                    (-0.5, 12.0, 2.5)])  # fmt: skip
    mask = torch.tensor([[True, True, False, True, True]])
    data = {"gt_boxes": boxes, "agent_mask": mask}
    index, present = script.nearest_lead(boxes, mask)
    assert index.tolist() == [4] and present.tolist() == [True]
    assert script.lead_features(data)[0].tolist() == pytest.approx([12.0 / 60.0, 2.5, 1.0])
    # nobody ahead in the corridor: all-zero features
    empty = {"gt_boxes": boxes, "agent_mask": torch.tensor([[True, True, False, False, False]])}
    assert script.lead_features(empty).abs().sum() == 0


def test_nearest_agents_are_sorted_by_distance_and_padded():
    script = load_study("planning_headroom")
    boxes = _boxes([(0.0, 30.0, 1.0), (3.0, -4.0, 2.0), (0.0, 1.0, 9.0)])
    mask = torch.tensor([[True, True, False]])  # the nearest is padding
    feats = script.nearest_agents_features({"gt_boxes": boxes, "agent_mask": mask}, k=4)
    slots = feats.view(4, 5)
    assert slots[0].tolist() == pytest.approx([3 / 60, -4 / 60, 0.0, 2.0, 1.0])
    assert slots[1].tolist() == pytest.approx([0.0, 30 / 60, 0.0, 1.0, 1.0])
    assert slots[2:].abs().sum() == 0  # the masked agent and the missing fourth slot


def test_lead_future_is_that_agents_true_future_over_the_plan_horizon():
    script = load_study("planning_headroom")
    boxes = _boxes([(0.0, 10.0, 1.0), (0.0, 20.0, 1.0)])
    future = torch.zeros(1, 2, 12, 2)
    future[0, 0, :, 1] = torch.arange(1, 13) * 6.0  # the lead: 6 m per step ahead
    fut_mask = torch.ones(1, 2, 12)
    fut_mask[0, 0, 4:] = 0  # leaves the annotations after 2 s
    data = {"gt_boxes": boxes, "agent_mask": torch.ones(1, 2, dtype=torch.bool),
            "agent_fut_traj": future, "agent_fut_mask": fut_mask}  # fmt: skip
    feats = script.lead_future_features(data)[0]
    xy, mask = feats[:12].view(6, 2), feats[12:]
    assert mask.tolist() == [1, 1, 1, 1, 0, 0]
    assert (xy[:, 1] * 60).tolist() == pytest.approx([6, 12, 18, 24, 0, 0])


def test_stop_line_features_read_the_distance_ahead_and_the_rule():
    script = load_study("planning_headroom")
    data = {
        "stop_line": torch.tensor([[[-3.0, 30.0], [3.0, 30.0]], [[0.0, 0.0], [0.0, 0.0]]]),
        "stop_rule": torch.tensor([1, 0]),
    }
    feats = script.stop_line_features(data)
    assert feats.tolist() == [[0.5, 1.0, 0.0], [0.0, 0.0, 0.0]]


@pytest.mark.slow  # a study's whole report; its features are tested above
def test_headroom_report_fits_every_planner_and_compares_with_blind():
    script = load_study("planning_headroom")
    train, val = _planning_data(5), _planning_data(2, seed=1)
    for data in (train, val):
        n = len(data["command"])
        data["gt_boxes"] = torch.zeros(n, 3, 9)
        data["gt_boxes"][:, 0, 1] = torch.linspace(5, 50, n)
        data["agent_mask"] = torch.ones(n, 3, dtype=torch.bool)
        data["agent_fut_traj"] = torch.zeros(n, 3, 12, 2)
        data["agent_fut_mask"] = torch.ones(n, 3, 12)
        data["stop_line"] = torch.zeros(n, 2, 2)
        data["stop_line"][::2, :, 1] = 20.0
        data["stop_rule"] = torch.zeros(n, dtype=torch.int64)
        data["stop_rule"][::4] = 1
    report = script.headroom_report(train, val, seeds=(0,), max_steps=600)
    for name in ("lead", "lead_future", "agents", "stop_line", "stop_line_lead"):
        expected = report[f"{name}_plan_l2_avg"] / report["blind_plan_l2_avg"] - 1
        assert report[f"{name}_vs_blind"] == pytest.approx(expected)
