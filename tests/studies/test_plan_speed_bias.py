"""``studies/plan_speed_bias.py``: desired speeds as the controller computes them, binned right."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.studies.loading import load_study


def test_a_constant_speed_plan_asks_for_that_speed():
    script = load_study("plan_speed_bias")
    steps = torch.arange(1, 7, dtype=torch.float32)
    plans = torch.zeros(2, 6, 2)
    plans[0, :, 1] = 4.0 * 0.5 * steps  # 4 m/s straight ahead, waypoints 0.5 s apart
    plans[1, :, 0] = 1.0 * 0.5 * steps  # 1 m/s to the right
    assert script.desired_speeds(plans) == pytest.approx([4.0, 1.0])


def test_the_table_bins_by_current_speed_and_counts_standing_starts():
    script = load_study("plan_speed_bias")
    current = np.array([0.0, 0.1, 2.0, 5.0, 5.0])
    wanted = {
        "expert": np.array([1.0, 0.0, 2.0, 5.0, 4.0]),
        "p": np.array([0.0, 0.0, 1.0, 4.0, 4.0]),
    }
    table = script.speed_table(current, wanted)
    assert table["0-0.3 m/s"]["samples"] == 2 and "p / current" not in table["0-0.3 m/s"]
    assert table["0.3-3 m/s"]["p / current"] == pytest.approx(0.5)
    assert table["3-6 m/s"]["expert"] == pytest.approx(4.5)
    assert table["3-6 m/s"]["p / current"] == pytest.approx(0.8)
    # Bench2Drive's rule: brake when the speed exceeds 1.1 x the desired one (5 > 1.1 x 4)
    assert table["3-6 m/s"]["p brakes"] == 1.0 and table["3-6 m/s"]["expert brakes"] == 0.5
    assert table["0.3-3 m/s"]["p brakes"] == 1.0 and table["0.3-3 m/s"]["expert brakes"] == 0.0
    assert table["6-40 m/s"] == {"samples": 0}
    standing = table["standing: asks to move"]
    assert standing == {"samples": 2, "expert": 0.5, "p": 0.0}
