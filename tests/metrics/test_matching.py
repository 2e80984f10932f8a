import torch

from ma2t_pl.metrics.matching import greedy_center_match

T = torch.tensor


def test_higher_score_takes_the_ground_truth_even_when_farther():
    # both predictions reach the one box; the 0.9 one (0.5 m away) wins over the closer 0.5 one
    pred = T([[0.2, 0.0], [0.5, 0.0]])
    match = greedy_center_match(pred, T([0.5, 0.9]), T([0, 0]), T([[0.0, 0.0]]), T([0]), 2.0)
    assert match.tolist() == [-1, 0]


def test_each_prediction_takes_its_nearest_free_box():
    gt = T([[0.0, 0.0], [1.0, 0.0]])
    pred = T([[0.9, 0.0], [0.8, 0.0]])  # first (score 0.9) takes box 1; second falls back to box 0
    match = greedy_center_match(pred, T([0.9, 0.8]), T([0, 0]), gt, T([0, 0]), 2.0)
    assert match.tolist() == [1, 0]


def test_other_class_and_threshold_distance_never_match():
    gt = T([[0.0, 0.0], [10.0, 0.0]])
    pred = T([[0.1, 0.0], [12.0, 0.0]])  # class mismatch; exactly 2 m (devkit: strict <)
    match = greedy_center_match(pred, T([0.9, 0.8]), T([1, 0]), gt, T([0, 0]), 2.0)
    assert match.tolist() == [-1, -1]


def test_empty_sides():
    assert (
        greedy_center_match(
            torch.zeros(0, 2),
            torch.zeros(0),
            torch.zeros(0, dtype=torch.long),
            T([[0.0, 0.0]]),
            T([0]),
            2.0,
        ).tolist()
        == []
    )
    assert greedy_center_match(
        T([[0.0, 0.0]]), T([1.0]), T([0]), torch.zeros(0, 2), torch.zeros(0, dtype=torch.long), 2.0
    ).tolist() == [-1]
