"""``LeadMetric``: the lead query's presence accuracy and gap / speed errors, by hand."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.metrics.lead import LeadMetric


def _out(logit: list[float], gap: list[float], speed: list[float]) -> dict[str, torch.Tensor]:
    return {
        "lead_logit": torch.tensor(logit),
        "lead_gap": torch.tensor(gap),
        "lead_speed": torch.tensor(speed),
    }


def test_accuracy_and_errors_over_batches_equal_hand_counts() -> None:
    m = LeadMetric(reach=48.0)
    # a lead 12 m ahead (found, 3 m and 1 m/s off); a free road (called free); a lead 60 m
    # ahead, beyond the reach (called present: wrong, and no gap error counted); unlabelled
    m.update(
        _out([1.0, -2.0, 0.5, 3.0], [15.0, 0.0, 30.0, 9.0], [6.0, 0.0, 0.0, 9.0]),
        {"lead": torch.tensor([[1, 1, 12, 5], [1, 0, 0, 0], [1, 1, 60, 8], [0, 0, 0, 0.0]])},
    )
    # a standing lead 20 m ahead, missed (logit < 0), 4 m and 2 m/s off
    m.update(_out([-1.0], [24.0], [2.0]), {"lead": torch.tensor([[1, 1, 20, 0.0]])})
    out = {k: float(v) for k, v in m.compute().items()}
    assert out["lead_accuracy"] == pytest.approx(2 / 4)
    assert out["lead_gap_mae"] == pytest.approx((3 + 4) / 2)
    assert out["lead_speed_mae"] == pytest.approx((1 + 2) / 2)


def test_no_query_or_no_labels_reports_nothing() -> None:
    m = LeadMetric(reach=48.0)
    m.update({"plan_traj": torch.zeros(1, 6, 2)}, {"lead": torch.ones(1, 4)})
    m.update(_out([1.0], [5.0], [1.0]), {"stop_rule": torch.zeros(1)})
    m.update(_out([1.0], [5.0], [1.0]), {"lead": torch.zeros(1, 4)})  # unlabelled
    assert m.compute() == {}
