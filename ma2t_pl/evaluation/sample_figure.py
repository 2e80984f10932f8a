"""The sample figure of ``ma2t evaluate --figure``: a sample's six cameras and its BEV, one
row per input condition (clean, attacked), with the GT and predicted boxes, the most likely
motion of each and the plan against the ego's future."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from datamodules.spec import CAMERA_NAMES, DEFAULT_BEV_GRID  # noqa: E402

SCORE_THRESHOLD = 0.3  # detections drawn


@dataclass
class SamplePanel:
    """One row of the sample figure: a title, the images the model saw, its outputs (batch 1)."""

    title: str
    img: torch.Tensor
    outputs: Mapping[str, Any]


def _box_corners(box: np.ndarray) -> np.ndarray:
    x, y, w, length, yaw = box[0], box[1], box[3], box[4], box[6]
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, w / 2]
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def _draw_bev(ax: Any, panel: SamplePanel, batch: Mapping[str, Any]) -> None:
    out = panel.outputs
    for box in batch["gt_boxes"][0][batch["agent_mask"][0]].cpu().numpy():
        ax.add_patch(Polygon(_box_corners(box), fill=False, ec="0.6", lw=0.8))
    if "det_boxes" in out:
        boxes = out["det_boxes"][0].detach().cpu().numpy()
        keep = (out["det_scores"][0].detach().cpu() > SCORE_THRESHOLD).numpy()
        for k in np.flatnonzero(keep):
            ax.add_patch(Polygon(_box_corners(boxes[k]), fill=False, ec="C0", lw=1.0))
            if "motion_trajs" in out:
                modes = out["motion_trajs"][0, k].detach().cpu().numpy()
                best = int(out["motion_scores"][0, k].argmax()) if "motion_scores" in out else 0
                ax.plot(modes[best, :, 0], modes[best, :, 1], color="C1", lw=0.8)
    gt = batch["ego_fut_traj"][0].cpu().numpy()
    ax.plot(gt[:, 0], gt[:, 1], "k--", lw=1.2, label="ego GT")
    plan = out["plan_traj"][0].detach().cpu().numpy()
    ax.plot(plan[:, 0], plan[:, 1], color="C3", marker="o", ms=2, lw=1.5, label="plan")
    ax.set_aspect("equal")
    grid = DEFAULT_BEV_GRID
    ax.set_xlim(grid.x_min, grid.x_max)
    ax.set_ylim(grid.y_min, grid.y_max)
    ax.set_xlabel("x (m, lidar)")
    ax.set_ylabel("y (m, forward)")
    ax.legend(fontsize=6, loc="lower right")


def draw_sample(path: Path, batch: Mapping[str, Any], panels: Sequence[SamplePanel]) -> Path:
    """Cameras (2 x 3) and BEV per panel: GT boxes grey, predicted boxes blue, their most likely
    motion orange, the plan red, the ego's future dashed."""
    n = len(CAMERA_NAMES)
    fig = plt.figure(figsize=(14, 3.6 * len(panels)))
    grid = fig.add_gridspec(2 * len(panels), 4, width_ratios=[1, 1, 1, 1.6])
    for row, panel in enumerate(panels):
        img = panel.img.detach().clamp(0, 1).cpu().numpy()
        for k in range(n):
            ax = fig.add_subplot(grid[2 * row + k // 3, k % 3])
            ax.imshow(img[k].transpose(1, 2, 0))
            ax.set_title(
                f"{panel.title}: {CAMERA_NAMES[k]}" if k == 0 else CAMERA_NAMES[k], fontsize=7
            )
            ax.axis("off")
        _draw_bev(fig.add_subplot(grid[2 * row : 2 * row + 2, 3]), panel, batch)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
