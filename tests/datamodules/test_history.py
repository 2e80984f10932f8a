"""``history=1``: every sample carries its scene's previous keyframe and the ego motion since."""

from __future__ import annotations

import pytest
import torch

from datamodules.datamodule import NuScenesDataModule


@pytest.fixture(scope="module")
def val_set(dataroot, tmp_path_factory):
    module = NuScenesDataModule(
        str(dataroot), "v1.0-mini", image_size=(16, 9), batch_size=2, num_workers=0,
        cache_dir=str(tmp_path_factory.mktemp("cache")), val_scenes=1, history=1,
    )  # fmt: skip
    module.prepare_data()
    module.setup("fit")
    return module.val_set


def test_each_sample_carries_the_previous_keyframe(val_set):
    first, second = val_set[0], val_set[1]  # frames 0 and 1 of the val scene
    assert int(second["frame_index"]) == 1
    assert not first["prev_valid"] and second["prev_valid"]
    assert torch.equal(first["prev_img"], first["img"])  # a scene's start repeats itself
    assert torch.equal(first["prev2lidar"], torch.eye(4))
    assert torch.equal(second["prev_img"], first["img"])
    assert torch.equal(second["prev_lidar2img"], first["lidar2img"])
    # previous lidar frame -> global -> this lidar frame
    expected = torch.linalg.inv(second["lidar2global"].double()) @ first["lidar2global"].double()
    assert torch.allclose(second["prev2lidar"].double(), expected, atol=1e-4)


def test_history_is_0_or_1():
    with pytest.raises(ValueError, match="data.history"):
        NuScenesDataModule(history=2)
