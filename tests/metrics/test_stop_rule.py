"""``StopRuleMetric``: the traffic-rule head's recall per rule and accuracy, by hand."""

from __future__ import annotations

import pytest
import torch

from datamodules.spec import STOP_RULE_NAMES
from ma2t_pl.metrics.stop_rule import StopRuleMetric


def _logits(guesses: list[int]) -> torch.Tensor:
    return torch.nn.functional.one_hot(torch.tensor(guesses), len(STOP_RULE_NAMES)).float()


def test_recall_per_rule_and_accuracy_over_batches_equal_hand_counts() -> None:
    m = StopRuleMetric()
    # rules 0 0 1 1 2 / 1 2: guesses right on 0, 1 (of 3 red lights) and 2 (of 2 stop signs)
    m.update(
        {"stop_rule_logits": _logits([0, 1, 1, 0, 2])}, {"stop_rule": torch.tensor([0, 0, 1, 1, 2])}
    )
    m.update({"stop_rule_logits": _logits([0, 2])}, {"stop_rule": torch.tensor([1, 2])})
    out = {k: float(v) for k, v in m.compute().items()}
    assert out["stop_rule_accuracy"] == pytest.approx(4 / 7)
    assert out["stop_rule_recall/none"] == pytest.approx(1 / 2)
    assert out["stop_rule_recall/red_light"] == pytest.approx(1 / 3)
    assert out["stop_rule_recall/stop_sign"] == pytest.approx(2 / 2)


def test_no_head_or_no_labels_reports_nothing() -> None:
    m = StopRuleMetric()
    m.update({"plan_traj": torch.zeros(2, 6, 2)}, {"stop_rule": torch.tensor([0, 1])})
    m.update({"stop_rule_logits": _logits([0, 1])}, {"ability": torch.tensor([0, 1])})
    assert m.compute() == {}


def test_a_rule_without_samples_has_no_recall() -> None:
    m = StopRuleMetric()
    m.update({"stop_rule_logits": _logits([0, 1])}, {"stop_rule": torch.tensor([0, 1])})
    assert "stop_rule_recall/stop_sign" not in m.compute()
