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


def test_dense_velocity_loss_reads_each_agent_centre_cell() -> None:
    from ma2t_pl.models.heatmap import dense_velocity_loss

    velocity_map = torch.zeros(1, 2, 4, 4)
    velocity_map[0, :, 0, 2] = torch.tensor([1.0, 2.0])  # the cell of (0.5, -2.5)
    boxes = torch.zeros(1, 3, 9)
    boxes[0, 0, :2] = torch.tensor([0.5, -2.5])
    boxes[0, 0, 7:9] = torch.tensor([1.5, 2.0])  # |1 - 1.5| + |2 - 2| = 0.5
    boxes[0, 1, :2] = torch.tensor([-3.0, 3.0])  # column 0, row 3: map 0 there
    boxes[0, 1, 7:9] = torch.tensor([-1.0, 0.25])  # 1.0 + 0.25
    boxes[0, 2, :2] = torch.tensor([9.0, 0.0])  # outside the grid: left out
    boxes[0, 2, 7:9] = torch.tensor([100.0, 100.0])
    mask = torch.tensor([[True, True, True]])
    loss = dense_velocity_loss(velocity_map, boxes, mask, GRID)
    torch.testing.assert_close(loss, torch.tensor((0.5 + 1.25) / 2))
    # a padding agent counts for nothing
    loss = dense_velocity_loss(velocity_map, boxes, torch.tensor([[True, False, False]]), GRID)
    torch.testing.assert_close(loss, torch.tensor(0.5))
    none = dense_velocity_loss(velocity_map, boxes, torch.zeros(1, 3, dtype=torch.bool), GRID)
    assert none == 0


def test_dense_velocity_is_added_at_the_peak_cell_and_starts_at_zero() -> None:
    from ma2t_pl.models.heatmap import DenseVelocityHead, add_dense_velocity

    head = DenseVelocityHead(8, GRID, (4, 4))
    bev = torch.randn(1, 8, 4, 4)
    code = torch.randn(1, 2, 10)
    peaks = torch.tensor([[[0.5, -2.5], [-3.0, 3.0]]])
    same, velocity_map = add_dense_velocity(head, bev, code, peaks)
    torch.testing.assert_close(same, code)  # zero-initialised: the model starts as without it
    assert velocity_map.shape == (1, 2, 4, 4)

    with torch.no_grad():
        head.net[-1].bias.copy_(torch.tensor([0.0, 0.0]))
    fake = torch.zeros(1, 2, 4, 4)
    fake[0, :, 0, 2] = torch.tensor([1.0, 2.0])
    torch.testing.assert_close(head.at(fake, peaks), torch.tensor([[[1.0, 2.0], [0.0, 0.0]]]))
    assert add_dense_velocity(None, bev, code, peaks) == (code, None)


def test_dense_offset_loss_targets_the_centre_within_its_cell() -> None:
    from ma2t_pl.models.heatmap import DenseOffsetHead, add_dense_offset, dense_offset_loss

    offset_map = torch.zeros(1, 2, 4, 4)
    offset_map[0, :, 0, 2] = torch.tensor([0.25, 0.5])  # the cell of (0.5, -2.5): centre (1, -3)
    boxes = torch.zeros(1, 3, 9)
    boxes[0, 0, :2] = torch.tensor([0.5, -2.5])  # offset (-0.5, 0.5): |0.25 + 0.5| + 0 = 0.75
    boxes[0, 1, :2] = torch.tensor([-3.0, 3.0])  # a cell's very centre, map 0 there: 0
    boxes[0, 2, :2] = torch.tensor([9.0, 0.0])  # outside the grid: left out
    mask = torch.tensor([[True, True, True]])
    torch.testing.assert_close(
        dense_offset_loss(offset_map, boxes, mask, GRID), torch.tensor(0.375)
    )

    head = DenseOffsetHead(8, GRID, (4, 4))
    code, peaks = torch.randn(1, 2, 10), torch.tensor([[[1.0, -3.0], [-3.0, 3.0]]])
    same, made = add_dense_offset(head, torch.randn(1, 8, 4, 4), code, peaks)
    torch.testing.assert_close(same, code)  # zero-initialised: the model starts as without it
    assert made.shape == (1, 2, 4, 4)
    moved = torch.cat([code[..., :2] + head.at(offset_map, peaks), code[..., 2:]], dim=-1)
    torch.testing.assert_close(moved[0, 0, :2], code[0, 0, :2] + torch.tensor([0.25, 0.5]))
    assert add_dense_offset(None, torch.randn(1, 8, 4, 4), code, peaks) == (code, None)
