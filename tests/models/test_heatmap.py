"""Centre-heatmap proposals: Gaussian targets, focal loss and peak picking on hand-made maps."""

from __future__ import annotations

import math

import torch

from datamodules.spec import BEVGrid
from ma2t_pl.models.heatmap import centre_heatmap_targets, focal_heatmap_loss, heatmap_peaks

GRID = BEVGrid(x_min=-4.0, x_max=4.0, y_min=-4.0, y_max=4.0)  # 4 x 4 cells of 2 m below


def test_target_is_one_at_the_centre_cell_and_gaussian_around_it() -> None:
    boxes = torch.zeros(1, 2, 9)
    boxes[0, 0, :2] = torch.tensor([0.5, -2.5])  # column 2, row 0
    boxes[0, 1, :2] = torch.tensor([9.0, 0.0])  # outside the grid
    labels = torch.tensor([[1, 0]])
    heat = centre_heatmap_targets(boxes, labels, torch.tensor([[True, True]]), GRID, (4, 4), 3)
    assert heat.shape == (1, 3, 4, 4)
    assert heat[0, 1, 0, 2] == 1.0
    torch.testing.assert_close(heat[0, 1, 1, 2], torch.tensor(math.exp(-0.5)))
    torch.testing.assert_close(heat[0, 1, 1, 3], torch.tensor(math.exp(-1.0)))
    assert heat[0, 0].sum() == 0 and heat[0, 2].sum() == 0  # the outside agent leaves no mark


def test_padding_agents_leave_no_mark() -> None:
    boxes = torch.zeros(1, 1, 9)
    heat = centre_heatmap_targets(
        boxes, torch.tensor([[-1]]), torch.tensor([[False]]), GRID, (4, 4), 2
    )
    assert heat.sum() == 0


def test_focal_loss_hand_value() -> None:
    target = torch.tensor([[[[1.0, 0.5]]]])
    logits = torch.zeros(1, 1, 1, 2)  # p = 0.5 everywhere
    # positive: log 2 * 0.5^2; negative: log 2 * 0.5^2 * (1 - 0.5)^4; one positive
    expected = math.log(2) * 0.25 + math.log(2) * 0.25 * 0.0625
    torch.testing.assert_close(focal_heatmap_loss(logits, target), torch.tensor(expected))


def test_peaks_are_local_maxima_first_with_their_class() -> None:
    logits = torch.full((1, 2, 3, 3), -5.0)
    logits[0, 1, 0, 0] = 3.0  # peak of class 1 at cell 0
    logits[0, 0, 0, 1] = 2.0  # its neighbour, higher than the far peak but not a local max
    logits[0, 0, 2, 2] = 1.0  # peak of class 0 at cell 8
    scores, labels, index = heatmap_peaks(logits, 2)
    assert index.tolist() == [[0, 8]]
    assert labels.tolist() == [[1, 0]]
    torch.testing.assert_close(scores, torch.sigmoid(torch.tensor([[3.0, 1.0]])))
