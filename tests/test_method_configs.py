"""The method configs say what their names promise: MA2T puts noise at every injection point."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from ma2t_pl.models.registry import MODELS

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.mark.parametrize("model", sorted(MODELS))
def test_ma2t_config_injects_noise_at_every_point_of_its_model(model: str):
    cfg = yaml.safe_load((CONFIGS / f"ma2t_{model}.yaml").read_text())["model"]
    points = set(cfg["adversary"]["points"])
    assert points == {p.name for p in MODELS[model].injection_points}
    # the image point uses the image baselines' budget (8/255), so only the feature points differ
    pinf = yaml.safe_load((CONFIGS / f"pinf_{model}.yaml").read_text())["model"]
    assert cfg["adversary"]["points"]["img"] == pinf["adversary"]["points"]["img"]
