"""A random but geometrically consistent batch in the layout of ``datamodules/spec.py``.

The cameras and lidar are those of ``datamodules.synthetic.rig`` (the nuScenes-like rig the renderer
uses), so ``lidar2img`` projects the lidar frame into the images as the real reader's batches do.
Contents are random but self-consistent (agent futures follow their velocities, the command follows
the ego future), enough for shape, gradient and overfitting tests; the datamodule's batches replace
it in integration tests.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from datamodules.spec import (
    AGENT_FUTURE_STEPS,
    CAMERA_NAMES,
    COMMAND_FORWARD,
    COMMAND_LEFT,
    COMMAND_RIGHT,
    COMMAND_THRESHOLD_M,
    DETECTION_CLASSES,
    MAP_CLASSES,
    MAP_VECTOR_CLASSES,
    MAP_VECTOR_POINTS,
    OCC_CLASSES,
    OCC_FRAMES,
    PLAN_STEPS,
    STOP_RULE_RED_LIGHT,
    BEVGrid,
)
from datamodules.synthetic.rig import camera_rig, lidar_calibration
from ma2t_pl.models.bev import bev_cell_centres


def nuscenes_like_rig(image_size: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """``(intrinsics [N, 3, 3], cam2lidar [N, 4, 4], lidar2img [N, 4, 4])`` of
    ``datamodules.synthetic.rig``."""

    lidar = lidar_calibration()
    lidar2ego = _pose(lidar.translation, lidar.rotation_matrix)
    intrinsics, cam2lidar, lidar2img = [], [], []
    for cam in camera_rig(image_size):
        c2l = np.linalg.inv(lidar2ego) @ _pose(cam.translation, cam.rotation_matrix)
        k4 = np.eye(4)
        k4[:3, :3] = cam.intrinsic
        intrinsics.append(cam.intrinsic)
        cam2lidar.append(c2l)
        lidar2img.append(k4 @ np.linalg.inv(c2l))
    return tuple(
        torch.as_tensor(np.stack(m), dtype=torch.float32)
        for m in (intrinsics, cam2lidar, lidar2img)
    )


def _pose(translation: tuple[float, float, float], rotation: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation
    return pose


def _command(last_x: float) -> int:
    if last_x >= COMMAND_THRESHOLD_M:
        return COMMAND_RIGHT
    if last_x <= -COMMAND_THRESHOLD_M:
        return COMMAND_LEFT
    return COMMAND_FORWARD


def _boxes_raster(centres: Tensor, yaws: Tensor, sizes: Tensor, cells: Tensor) -> Tensor:
    """1 on cells whose centre lies inside any of the boxes ``centres [K, 2]``."""

    d = cells.unsqueeze(2) - centres  # [H, W, K, 2]
    along = d[..., 0] * yaws.cos() + d[..., 1] * yaws.sin()
    across = -d[..., 0] * yaws.sin() + d[..., 1] * yaws.cos()
    inside = (along.abs() <= sizes[:, 1] / 2) & (across.abs() <= sizes[:, 0] / 2)
    return inside.any(-1).float()


def make_batch(
    batch_size: int = 2,
    image_size: tuple[int, int] = (128, 72),
    grid: BEVGrid = BEVGrid(),  # noqa: B008 (frozen dataclass)
    seed: int = 0,
    num_agents: int = 6,
    num_vectors: int = 4,
) -> dict[str, Any]:
    """A collated batch; the last agent and map vector of every odd sample are padding."""

    g = torch.Generator().manual_seed(seed)
    width, height = image_size
    b, a, v = batch_size, num_agents, num_vectors
    n = len(CAMERA_NAMES)
    intrinsics, cam2lidar, lidar2img = nuscenes_like_rig(image_size)

    def rand(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=g)

    real = torch.ones(b, a, dtype=torch.bool)
    real[1::2, -1] = False
    labels = torch.randint(0, len(DETECTION_CLASSES), (b, a), generator=g)
    xy = (rand(b, a, 2) - 0.5) * 0.8 * (grid.x_max - grid.x_min)
    size = torch.stack([1.5 + rand(b, a), 3.5 + 2 * rand(b, a), 1.5 + rand(b, a)], -1)
    yaw = (rand(b, a) - 0.5) * 2 * math.pi
    vel = (rand(b, a, 2) - 0.5) * 10
    boxes = torch.cat([xy, torch.full((b, a, 1), -1.0), size, yaw[..., None], vel], -1)
    steps = torch.arange(1, AGENT_FUTURE_STEPS + 1, dtype=torch.float32) * 0.5
    fut = xy.unsqueeze(2) + vel.unsqueeze(2) * steps[:, None]
    fut_mask = (
        torch.arange(AGENT_FUTURE_STEPS)
        < torch.randint(4, AGENT_FUTURE_STEPS + 1, (b, a, 1), generator=g)
    ).float()
    fut_mask = fut_mask * real.unsqueeze(-1)

    speed = 2 + 8 * rand(b)
    curve = (rand(b) - 0.5) * 1.5
    t = torch.arange(1, PLAN_STEPS + 1, dtype=torch.float32) * 0.5
    ego_fut = torch.stack([curve[:, None] * t**2, speed[:, None] * t], -1)
    ego_mask = torch.ones(b, PLAN_STEPS)
    ego_mask[1::2, -1] = 0.0
    command = torch.tensor(
        [_command(ego_fut[i, int(ego_mask[i].sum()) - 1, 0].item()) for i in range(b)]
    )

    cells = bev_cell_centres(grid, grid.shape)
    occ_ids = torch.tensor([DETECTION_CLASSES.index(c) for c in OCC_CLASSES])
    occ = torch.zeros(b, OCC_FRAMES, *grid.shape)
    for i in range(b):
        keep = real[i] & torch.isin(labels[i], occ_ids)
        for f in range(OCC_FRAMES):
            centres = xy[i] if f == 0 else fut[i, :, f - 1]
            occ[i, f] = _boxes_raster(centres[keep], yaw[i][keep], size[i, keep, :2], cells)
    map_masks = torch.stack(
        [
            (cells[..., 0].abs() < 8).float(),
            ((cells[..., 0].abs() - 2).abs() < 0.5).float(),
            ((cells[..., 1] - 12).abs() < 2).float() * (cells[..., 0].abs() < 8).float(),
        ]
    ).expand(b, len(MAP_CLASSES), *grid.shape)

    start = (rand(b, v, 1, 2) - 0.5) * 50
    direction = torch.nn.functional.normalize(rand(b, v, 1, 2) - 0.5, dim=-1)
    length = torch.linspace(0, 10, MAP_VECTOR_POINTS)[:, None]
    vectors = start + direction * length
    vector_labels = torch.randint(0, len(MAP_VECTOR_CLASSES), (b, v), generator=g)
    vector_labels[1::2, -1] = -1

    return {
        "img": rand(b, n, 3, height, width),
        "lidar2img": lidar2img.expand(b, -1, -1, -1).clone(),
        "cam_intrinsic": intrinsics.expand(b, -1, -1, -1).clone(),
        "cam2lidar": cam2lidar.expand(b, -1, -1, -1).clone(),
        "ego_status": torch.stack([speed, torch.zeros(b), torch.zeros(b), torch.zeros(b)], -1),
        "command": command,
        "ego_fut_traj": ego_fut,
        "ego_fut_mask": ego_mask,
        "gt_boxes": boxes * real.unsqueeze(-1),
        "gt_labels": torch.where(real, labels, -1),
        "gt_instance": torch.where(real, torch.arange(b * a).view(b, a), -1),
        "agent_mask": real,
        "agent_fut_traj": fut * real[..., None, None],
        "agent_fut_yaw": yaw.unsqueeze(-1).expand(b, a, AGENT_FUTURE_STEPS) * real.unsqueeze(-1),
        "agent_fut_mask": fut_mask,
        "map_masks": map_masks.clone(),
        "map_vectors": vectors * (vector_labels >= 0)[..., None, None],
        "map_vector_labels": vector_labels,
        "occ_future": occ,
        "occ_mask": torch.ones(b, occ.shape[1]),
        # a red light's line 12 m ahead for every other sample, none for the rest
        "stop_line": torch.tensor([[-3.0, 12.0], [3.0, 12.0]]).expand(b, 2, 2)
        * (torch.arange(b) % 2 == 0).float()[:, None, None],
        "stop_rule": (torch.arange(b) % 2 == 0).long() * STOP_RULE_RED_LIGHT,
        # every sample labelled; a lead 15 m ahead at 5 m/s for the odd ones
        "lead": torch.tensor([1.0, 1.0, 15.0, 5.0]).expand(b, 4)
        * torch.tensor([1.0, 0.0, 0.0, 0.0]).where(torch.arange(b)[:, None] % 2 == 0, 1.0),
        "lidar2global": torch.eye(4).expand(b, 4, 4).clone(),
        "scene_index": torch.zeros(b, dtype=torch.long),
        "frame_index": torch.arange(b),
        "timestamp": torch.arange(b) * 500_000,
        "sample_token": [f"sample-{seed}-{i}" for i in range(b)],
        "scene_token": [f"scene-{seed}"] * b,
    }
