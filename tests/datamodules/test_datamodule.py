"""The datamodule's batches against the spec layout, eval order and the DDP eval sampler."""

from __future__ import annotations

import pytest
import torch
from lightning.pytorch import Trainer

from datamodules import spec
from datamodules.datamodule import NuScenesDataModule
from datamodules.samplers import SceneBlockSampler

B, N, A, V = 4, len(spec.CAMERA_NAMES), spec.MAX_AGENTS, spec.MAX_MAP_VECTORS
HB, WB = spec.DEFAULT_BEV_GRID.shape
W, H = 16, 9
EXPECTED = {
    "img": (torch.float32, (B, N, 3, H, W)),
    "lidar2img": (torch.float32, (B, N, 4, 4)),
    "cam_intrinsic": (torch.float32, (B, N, 3, 3)),
    "cam2lidar": (torch.float32, (B, N, 4, 4)),
    "ego_status": (torch.float32, (B, 4)),
    "command": (torch.int64, (B,)),
    "ego_fut_traj": (torch.float32, (B, spec.PLAN_STEPS, 2)),
    "ego_fut_mask": (torch.float32, (B, spec.PLAN_STEPS)),
    "gt_boxes": (torch.float32, (B, A, 9)),
    "gt_labels": (torch.int64, (B, A)),
    "gt_instance": (torch.int64, (B, A)),
    "agent_mask": (torch.bool, (B, A)),
    "agent_fut_traj": (torch.float32, (B, A, spec.AGENT_FUTURE_STEPS, 2)),
    "agent_fut_yaw": (torch.float32, (B, A, spec.AGENT_FUTURE_STEPS)),
    "agent_fut_mask": (torch.float32, (B, A, spec.AGENT_FUTURE_STEPS)),
    "map_masks": (torch.float32, (B, len(spec.MAP_CLASSES), HB, WB)),
    "map_vectors": (torch.float32, (B, V, spec.MAP_VECTOR_POINTS, 2)),
    "map_vector_labels": (torch.int64, (B, V)),
    "occ_future": (torch.float32, (B, spec.OCC_FRAMES, HB, WB)),
    "occ_mask": (torch.float32, (B, spec.OCC_FRAMES)),
    "lidar2global": (torch.float32, (B, 4, 4)),
    "scene_index": (torch.int64, (B,)),
    "frame_index": (torch.int64, (B,)),
    "timestamp": (torch.int64, (B,)),
    "ability": (torch.int64, (B,)),
    "stop_line": (torch.float32, (B, 2, 2)),
    "stop_rule": (torch.int64, (B,)),
    "lead": (torch.float32, (B, 4)),
}


@pytest.fixture(scope="module")
def dm(dataroot, tmp_path_factory) -> NuScenesDataModule:
    module = NuScenesDataModule(
        str(dataroot), "v1.0-mini", image_size=(W, H), batch_size=B, num_workers=0,
        cache_dir=str(tmp_path_factory.mktemp("cache")), val_scenes=1,
    )  # fmt: skip
    module.prepare_data()
    module.setup("fit")
    return module


def test_collated_batch_matches_the_spec_layout(dm):
    batch = next(iter(dm.train_dataloader()))
    assert set(batch) == set(EXPECTED) | {"sample_token", "scene_token"}
    for key, (dtype, shape) in EXPECTED.items():
        assert batch[key].dtype == dtype, key
        assert tuple(batch[key].shape) == shape, key
    assert len(batch["sample_token"]) == B and isinstance(batch["scene_token"][0], str)
    assert batch["img"].min() >= 0.0 and batch["img"].max() <= 1.0
    # no synthetic expansion (as in real nuScenes): free driving, no stop line
    assert (batch["ability"] == spec.ABILITY_NONE).all() and (batch["stop_rule"] == 0).all()
    assert (batch["stop_line"] == 0).all()
    assert (batch["lead"] == 0).all()  # the lead is unlabelled: its loss term stays off


def test_split_by_scene_and_val_keeps_scene_order(dm):
    assert len(dm.train_set) == 16 and len(dm.val_set) == 8  # scenes 1-2 train, 3 val
    frames, scenes, images = [], [], []
    for batch in dm.val_dataloader():
        frames += batch["frame_index"].tolist()
        scenes += batch["scene_index"].tolist()
        images.append(batch["img"][:, 1].mean(dim=(1, 2, 3)))
    assert frames == list(range(8)) and scenes == [2] * 8
    # CAM_FRONT_RIGHT of frame k is the constant colour 30 + k.
    expected = (30 + torch.arange(8, dtype=torch.float32)) / 255
    torch.testing.assert_close(torch.cat(images), expected, atol=2 / 255, rtol=0)


def test_val_targets_survive_the_cache(dm):
    sample = dm.val_set[0]
    assert sample["command"].item() == spec.COMMAND_RIGHT  # scene-0003 drifts right
    assert sample["occ_future"][0].sum().item() == 8  # the car's 2 x 4 cells
    assert sample["map_masks"][0].sum().item() == 10 * HB


@pytest.mark.parametrize("world", [2, 3, 5])
def test_scene_block_sampler_covers_each_sample_once_in_order(dm, world):
    per_rank = [list(SceneBlockSampler(dm.train_set, world, r)) for r in range(world)]
    flat = [i for indices in per_rank for i in indices]
    assert flat == list(range(len(dm.train_set)))  # no duplicates, no padding, in order
    lengths = dm.train_set.scene_lengths
    for indices in per_rank:  # whole scenes only
        scenes = [dm.train_set.index[i][0] for i in indices]
        assert all(scenes.count(s) == lengths[s] for s in set(scenes))
    assert sum(len(indices) > 0 for indices in per_rank) == min(world, len(lengths))


def test_lightning_ddp_leaves_the_eval_sampler_alone(dm, dataroot):
    trainer = Trainer(accelerator="cpu", devices=2, strategy="ddp", logger=False)  # not launched
    two = NuScenesDataModule(
        str(dataroot), "v1.0-mini", image_size=(W, H), batch_size=B, num_workers=0,
        cache_dir=str(dm.cache_root), val_scenes=2,
    )  # fmt: skip
    two.setup("fit")  # the cache dm built
    two.trainer = dm.trainer = trainer
    try:
        loader = two.val_dataloader()
        assert isinstance(loader.sampler, SceneBlockSampler)
        assert not trainer._data_connector._requires_distributed_sampler(loader)
        assert (loader.sampler.num_replicas, loader.sampler.rank) == (2, 0)
        with pytest.raises(ValueError, match=r"leave rank\(s\) \[0\] without a val batch"):
            dm.val_dataloader()  # one val scene for two ranks
    finally:
        two.trainer = dm.trainer = None
