"""The geometric BEV lifting: points land in the cameras that see them, nowhere else."""

from __future__ import annotations

import pytest
import torch

from datamodules.spec import CAMERA_NAMES, BEVGrid
from ma2t_pl.models.backbone import ImageBackbone
from ma2t_pl.models.bev import BEVEncoder, bev_cell_centres, lift_features, project_points
from ma2t_pl.models.registry import build_model
from tests.fake_batch import make_batch, nuscenes_like_rig


def camera_index_features(height: int = 9, width: int = 16) -> torch.Tensor:
    """``[1, 6, 1, h, w]`` where camera ``i``'s feature map is the constant ``i + 1``."""

    values = torch.arange(1.0, len(CAMERA_NAMES) + 1)
    return values.view(1, -1, 1, 1, 1).expand(1, len(CAMERA_NAMES), 1, height, width).clone()


def test_bev_cell_centres_follow_the_spec_indexing() -> None:
    centres = bev_cell_centres(BEVGrid(-32.0, 32.0, -32.0, 32.0), (64, 64))
    assert centres[0, 0].tolist() == [-31.5, -31.5]
    assert centres[0, 1].tolist() == [-30.5, -31.5]  # columns run along +x
    assert centres[1, 0].tolist() == [-31.5, -30.5]  # rows run along +y (forward)


def test_a_point_ahead_projects_to_the_front_camera_centre_column() -> None:
    _, _, lidar2img = nuscenes_like_rig((128, 72))
    uv, depth = project_points(torch.tensor([[0.0, 30.0, 0.0]]), lidar2img[None])
    front = CAMERA_NAMES.index("CAM_FRONT")
    assert depth[0, front, 0].item() == pytest.approx(30.0 - 1.70 + 0.94, abs=0.05)
    assert uv[0, front, 0, 0].item() == pytest.approx(64.0, abs=0.2)
    assert depth[0, CAMERA_NAMES.index("CAM_BACK"), 0] < 0


@pytest.mark.parametrize(
    ("xy", "camera"),
    [
        ((0.0, 20.0), "CAM_FRONT"),
        ((0.0, -20.0), "CAM_BACK"),
        ((-20.0, 14.0), "CAM_FRONT_LEFT"),
        ((20.0, -8.0), "CAM_BACK_RIGHT"),
    ],
)
def test_lifting_reads_the_camera_that_sees_the_point(xy: tuple[float, float], camera: str) -> None:
    _, _, lidar2img = nuscenes_like_rig((128, 72))
    point = torch.tensor([[xy[0], xy[1], -1.0]])
    lifted = lift_features(camera_index_features(), lidar2img[None], point, (72, 128))
    assert lifted.item() == pytest.approx(CAMERA_NAMES.index(camera) + 1.0)


def test_lifting_gives_zero_where_no_camera_looks() -> None:
    _, _, lidar2img = nuscenes_like_rig((128, 72))
    straight_up = torch.tensor([[0.94, 0.0, 200.0]])  # far above the rig: outside every image
    lifted = lift_features(camera_index_features(), lidar2img[None], straight_up, (72, 128))
    assert lifted.item() == 0.0


def test_encoder_rejects_mismatched_calibration() -> None:
    encoder = BEVEncoder(BEVGrid(), dim=16, size=(8, 8))
    with pytest.raises(ValueError, match="lidar2img"):
        encoder(torch.zeros(1, 6, 16, 9, 16), torch.zeros(1, 5, 4, 4), (72, 128))


@pytest.mark.parametrize(("stride", "size"), [(8, (9, 16)), (4, (18, 32))])
def test_backbone_stride_sets_the_feature_resolution(stride: int, size: tuple[int, int]) -> None:
    backbone = ImageBackbone(16, stride=stride)
    assert backbone(torch.rand(1, 2, 3, 72, 128)).shape == (1, 2, 16, *size)


@pytest.mark.parametrize("name", ["uniad_mini", "vad_mini"])
def test_a_stride_4_model_trains_like_the_default(name: str) -> None:
    model = build_model(name, dim=16, num_queries=8, bev_size=(16, 16), image_stride=4)
    losses = model(make_batch(1)).losses
    sum(losses.values()).backward()
    assert all(torch.isfinite(v) for v in losses.values())
    assert model.backbone.layers[0][0].weight.grad is not None
    with pytest.raises(ValueError, match="stride must be 4 or 8"):
        ImageBackbone(16, stride=2)
