"""``studies/planning_data_scaling.py``: the grey-image data and the simulator's inputs are right."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from datamodules.datamodule import NuScenesDataModule
from datamodules.samples import collate_samples
from ma2t_pl.baselines import PLAN_KEYS, gather
from tests.conftest import SMALL_IMAGE_SIZE
from tests.studies.loading import load_study
from tests.test_baselines import _planning_data

script = load_study("planning_data_scaling")


def test_simulator_features_are_the_egos_obstacle_and_route_limits():
    feats = script.simulator_features(seed=0, index=3, samples=12)
    assert feats.shape == (12, script.SIM_FEATURES)
    gap, present, limits = feats[:, 0], feats[:, 2], feats[:, script.BLOCKER_FEATURES :]
    line_gap, line_present = feats[:, 3], feats[:, 4]
    for g, p in ((gap, present), (line_gap, line_present)):
        assert set(np.unique(p)) <= {0.0, 1.0}
        assert np.all(g[p == 0] == 1.0)  # none: the capped gap
        assert np.all((g[p == 1] >= -0.01) & (g[p == 1] <= 1.0))  # capped far away
    assert line_present.any()  # scene 3 stops at a red light
    assert np.all((limits > 0) & (limits <= script.SPEED_CAP))
    np.testing.assert_array_equal(feats, script.simulator_features(seed=0, index=3, samples=12))


def test_grey_image_dataroot_has_the_rendered_ones_planning_targets(small_dataroot, tmp_path):
    # the same seed and scenes as the rendered fixture, written without images
    grey = script.write_annotation_dataroot(
        tmp_path / "grey", 2, seed=7, workers=1, samples=4, version="v1.0-mini"
    )
    common = dict(version="v1.0-mini", val_scenes=1, num_workers=0, batch_size=8)
    dm = NuScenesDataModule(
        dataroot=str(grey), image_size=script.GREY_IMAGE_SIZE, cache_dir=str(tmp_path / "c"),
        **common,
    )  # fmt: skip
    rendered = NuScenesDataModule(
        dataroot=str(small_dataroot), image_size=SMALL_IMAGE_SIZE, cache_dir=str(tmp_path / "r"),
        **common,
    )  # fmt: skip
    dm.setup("fit")
    rendered.setup("fit")
    ours = script.planning_samples(dm, train=True)
    in_order = DataLoader(rendered.train_set, batch_size=8, collate_fn=collate_samples)
    theirs = gather(in_order, PLAN_KEYS + ("gt_boxes", "agent_mask", "scene_index"))
    for key in theirs:
        torch.testing.assert_close(ours[key], theirs[key], msg=key)
    assert ours["frame_index"].tolist() == [0, 1, 2, 3]


@pytest.mark.slow  # a study's whole report; its features are tested above
def test_scaling_report_fits_each_size_on_its_first_scenes():
    train, val = _planning_data(6), _planning_data(2, seed=1)
    for data in (train, val):
        n = len(data["command"])
        data["gt_boxes"] = torch.zeros(n, 3, 9)
        data["agent_mask"] = torch.ones(n, 3, dtype=torch.bool)
        data["sim"] = torch.rand(n, script.SIM_FEATURES, generator=torch.Generator().manual_seed(n))
    done = []
    report = script.scaling_report(
        train, val, sizes=[3, 6], seeds=(0,), max_steps=100, on_size=lambda n, r: done.append(n)
    )
    assert sorted(report) == done == [3, 6]
    for row in report.values():
        assert set(script.PLANNER_INPUTS) <= set(row)
        assert row["route_vs_blind"] == pytest.approx(row["route"] / row["blind"] - 1)
    assert report[3]["blind"] != report[6]["blind"]  # different training scenes
    only = script.scaling_report(
        train, val, sizes=[3], seeds=(0,), max_steps=100, planners=("route",)
    )
    assert set(only[3]) == {"blind", "route", "route_vs_blind"}
    assert only[3]["route"] == report[3]["route"]  # each planner's fit stands alone


def test_annotation_samples_split_the_scenes_and_carry_the_simulator_inputs(tmp_path):
    train, val = script.annotation_samples(str(tmp_path), scenes=3, val_scenes=1, seed=0, workers=1)
    assert train["scene_index"].unique().tolist() == [0, 1]
    assert val["scene_index"].unique().tolist() == [2]
    for data in (train, val):
        assert data["sim"].shape == (len(data["command"]), script.SIM_FEATURES)
    again, _ = script.annotation_samples(str(tmp_path), scenes=3, val_scenes=1, seed=0, workers=1)
    assert torch.equal(again["ego_fut_traj"], train["ego_fut_traj"])  # the kept dataroot reused
