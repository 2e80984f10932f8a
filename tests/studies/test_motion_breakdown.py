"""``studies/motion_error_breakdown.py`` judges exactly the agents MotionMetric judges."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from ma2t_pl.metrics.motion import MotionMetric
from tests.metrics.test_motion import _scene
from tests.studies.loading import load_study


def test_breakdown_agrees_with_the_metric_and_isolates_the_centre_error():
    out, batch = _scene()
    batch["img"] = torch.zeros(1, 6, 3, 4, 4)
    metric = MotionMetric()
    metric.update(out, batch)
    expected = {k: float(v) for k, v in metric.compute().items()}
    rows = load_study("motion_error_breakdown").breakdown(
        lambda b: SimpleNamespace(outputs=out), [batch]
    )
    assert len(rows["min_ade"]) == expected["motion_matched"] == 2
    assert float(rows["min_ade"].mean()) == pytest.approx(expected["motion_min_ade"])
    assert float(rows["cv_oracle_ade"].mean()) == pytest.approx(expected["motion_cv_min_ade"])
    # det 0 sits 0.5 m right of car 0, det 1 0.3 m off the pedestrian in y
    assert rows["centre_error"].tolist() == pytest.approx([0.5, 0.3])
    # moved by truth - detection = -0.5 m in x: the car's mode 0 (+1 m) is then 0.5 m off
    # everywhere, its mode 1 0.5 m off at 11 steps and 2.5 m at the last: min ADE 0.5
    assert float(rows["min_ade_at_true_centre"][0]) == pytest.approx(0.5)
    # the detected-centre baseline is the metric's motion_cv_det_min_ade
    assert float(rows["cv_at_detected_centre_ade"].mean()) == pytest.approx(
        expected["motion_cv_det_min_ade"]
    )


def test_centre_error_splits_along_and_across_the_ray_from_the_ego():
    out, batch = _scene()
    batch["img"] = torch.zeros(1, 6, 3, 4, 4)
    out["det_boxes"][0, 1, 0:2] = torch.tensor([10.4, 0.3])  # pedestrian at (10, 0): 0.4 deeper
    rows = load_study("motion_error_breakdown").breakdown(
        lambda b: SimpleNamespace(outputs=out), [batch]
    )
    assert float(rows["centre_error"][1]) == pytest.approx(0.5)
    assert float(rows["centre_error_along_ray"][1]) == pytest.approx(0.4)
    assert float(rows["centre_error_across_ray"][1]) == pytest.approx(0.3)


@pytest.mark.parametrize("split", ["val", "train"])
def test_the_script_runs_on_a_checkpoint_and_a_split(
    split: str, small_dataroot, tmp_path, monkeypatch, capsys
):
    from ma2t_pl.models import VADMini

    monkeypatch.setenv("MA2T_CACHE", str(tmp_path / "cache"))
    torch.manual_seed(0)
    tiny = {"dim": 8, "num_queries": 8, "bev_size": (8, 8), "image_stride": 4, "history": 1}
    model = VADMini(**tiny)
    ckpt = tmp_path / "tiny.ckpt"
    torch.save({"state_dict": {f"model.{k}": v for k, v in model.state_dict().items()}}, ckpt)
    args = [
        "--model", "vad_mini", "--checkpoint", str(ckpt), "--dataroot", str(small_dataroot),
        "--version", "v1.0-mini", "--val-scenes", "1", "--batches", "1", "--split", split,
        "--history", "1", "--model-arg", "dim=8", "--model-arg", "num_queries=8",
        "--model-arg", "bev_size=[8, 8]", "--model-arg", "image_stride=4",
    ]  # fmt: skip
    load_study("motion_error_breakdown").main(args)
    out = capsys.readouterr().out
    assert f"({split}):" in out and "velocity_error" in out


def test_one_pixel_row_spans_distance_squared_over_focal_times_height():
    script = load_study("motion_error_breakdown")
    # default rig: front camera focal 1266 px at 1600 wide, scaled to 128 (101.28 px), 1.51 m up
    depth = script.depth_per_pixel_row(torch.tensor([10.0, 20.0]))
    assert depth.tolist() == pytest.approx([100 / (101.28 * 1.51), 400 / (101.28 * 1.51)])
    # twice the image resolution halves it
    finer = script.depth_per_pixel_row(torch.tensor([10.0]), image_size=(256, 144))
    assert float(finer) == pytest.approx(float(depth[0]) / 2)
    rows = {
        "true_distance": torch.tensor([5.0, 15.0, 25.0, 44.0]),  # the last near a grid corner
        "centre_error_along_ray": torch.tensor([0.1, 0.2, 0.3, 0.4]),
    }
    table = script.by_distance(rows).splitlines()
    assert len(table) == 5 and table[2].split()[:4] == ["10-20", "m", "1", "0.20"]
    assert table[4].split()[:4] == ["32-48", "m", "1", "0.40"]  # every agent falls in a bin
