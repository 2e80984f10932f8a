"""``history=T``: every sample carries its scene's previous T keyframes and the ego motion since."""

from __future__ import annotations

import pytest
import torch

from datamodules.datamodule import NuScenesDataModule


@pytest.fixture(scope="module")
def val_set(dataroot, tmp_path_factory):
    module = NuScenesDataModule(
        str(dataroot), "v1.0-mini", image_size=(16, 9), batch_size=2, num_workers=0,
        cache_dir=str(tmp_path_factory.mktemp("cache")), val_scenes=1, history=2,
    )  # fmt: skip
    module.prepare_data()
    module.setup("fit")
    return module.val_set


def test_each_sample_carries_the_previous_keyframes_nearest_first(val_set):
    first, second, third = val_set[0], val_set[1], val_set[2]  # frames 0-2 of the val scene
    assert int(third["frame_index"]) == 2
    assert third["prev_img"].shape == (2, *third["img"].shape)
    assert first["prev_valid"].tolist() == [False, False]
    assert second["prev_valid"].tolist() == [True, False]
    assert third["prev_valid"].tolist() == [True, True]
    assert torch.equal(first["prev_img"][1], first["img"])  # before a scene's start: itself
    assert torch.equal(first["prev2lidar"][0], torch.eye(4))
    assert torch.equal(second["prev_img"][1], first["img"])  # frame -1 clamps to frame 0
    assert torch.equal(third["prev_img"][0], second["img"])
    assert torch.equal(third["prev_img"][1], first["img"])
    assert torch.equal(third["prev_lidar2img"][1], first["lidar2img"])
    # previous lidar frame -> global -> this lidar frame, for each history frame
    inv = torch.linalg.inv(third["lidar2global"].double())
    for k, earlier in enumerate((second, first)):
        expected = inv @ earlier["lidar2global"].double()
        assert torch.allclose(third["prev2lidar"][k].double(), expected, atol=1e-4)


@pytest.mark.parametrize("history", [-1, 5])
def test_history_out_of_range_names_the_option(history):
    with pytest.raises(ValueError, match="data.history must be 0 to 4"):
        NuScenesDataModule(history=history)
