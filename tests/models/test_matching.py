"""Hungarian matching against brute force, and the costs the models match on."""

from __future__ import annotations

import itertools

import pytest
import torch

from ma2t_pl.models.layers import encode_boxes
from ma2t_pl.models.matching import (
    hungarian,
    match_detections,
    match_polylines,
    polyline_distance,
)


def brute_force_cost(cost: torch.Tensor) -> float:
    q, g = cost.shape
    if q >= g:
        return min(
            sum(cost[r, c] for c, r in enumerate(rows))
            for rows in itertools.permutations(range(q), g)
        )
    return min(
        sum(cost[r, c] for r, c in enumerate(cols)) for cols in itertools.permutations(range(g), q)
    )


@pytest.mark.parametrize("shape", [(3, 3), (5, 3), (2, 4), (4, 4)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hungarian_equals_brute_force(shape: tuple[int, int], seed: int) -> None:
    cost = torch.rand(shape, generator=torch.Generator().manual_seed(seed))
    rows, cols = hungarian(cost)
    assert len(rows) == min(shape)
    assert len(set(rows.tolist())) == len(rows) and len(set(cols.tolist())) == len(cols)
    assert cost[rows, cols].sum().item() == pytest.approx(float(brute_force_cost(cost)), abs=1e-6)


def test_hungarian_rejects_nan() -> None:
    with pytest.raises(ValueError, match="NaN"):
        hungarian(torch.tensor([[0.0, float("nan")]]))


def test_polyline_distance_ignores_direction() -> None:
    line = torch.stack([torch.linspace(0, 1, 5), torch.zeros(5)], -1)
    shifted = line + torch.tensor([0.1, 0.2])
    dist = polyline_distance(line[None], torch.stack([line.flip(0), shifted]))
    # mean over points and the two coordinates: (0.1 + 0.2) / 2
    assert dist[0, 0].item() == pytest.approx(0.0, abs=1e-6)
    assert dist[0, 1].item() == pytest.approx(0.15, abs=1e-6)


def test_match_detections_returns_agent_indices_skipping_padding() -> None:
    # agents 0 and 2 are real; query 1 sits on agent 2 and query 0 on agent 0
    boxes = torch.zeros(1, 3, 9)
    boxes[0, :, 3:6] = torch.tensor([2.0, 4.0, 1.5])
    boxes[0, 0, :2] = torch.tensor([10.0, 0.0])
    boxes[0, 2, :2] = torch.tensor([-5.0, 8.0])
    labels = torch.tensor([[0, -1, 5]])
    mask = torch.tensor([[True, False, True]])
    code = encode_boxes(boxes[:, [0, 2, 2]])
    code[0, 2, :2] += 20.0  # query 2 is far from everything
    logits = torch.full((1, 3, 11), -5.0)
    logits[0, 0, 0] = logits[0, 1, 5] = logits[0, 2, 5] = 5.0
    ((q, g),) = match_detections(logits, code, boxes, labels, mask)
    assert dict(zip(q.tolist(), g.tolist(), strict=True)) == {0: 0, 1: 2}


def test_match_polylines_handles_a_sample_without_vectors() -> None:
    pts = torch.rand(2, 4, 20, 2)
    logits = torch.zeros(2, 4, 4)
    labels = torch.tensor([[1, 0, -1], [-1, -1, -1]])
    gt = pts[:, [2, 0, 1]]
    first, second = match_polylines(logits, pts, gt, labels)
    assert dict(zip(first[0].tolist(), first[1].tolist(), strict=True)) == {2: 0, 0: 1}
    assert second[0].numel() == 0 and second[1].numel() == 0
