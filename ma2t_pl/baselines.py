"""Trivial baselines a trained model must beat, computed from the targets alone.

They answer "does the model use its cameras?": a planner that sees only the ego status and the
command (the AD-MLP lesson), the per-command mean trajectory, constant-velocity extrapolation of
the *true* current velocity for motion, and all-background maps and occupancy (IoU 0).
``ma2t baselines`` prints them for the validation split of a datamodule config.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from datamodules.spec import COMMAND_NAMES, KEYFRAME_HZ, PLAN_STEPS
from ma2t_pl.metrics.planning import horizon_index, plan_l2_errors

PLAN_KEYS = ("ego_status", "command", "ego_fut_traj", "ego_fut_mask")
MOTION_KEYS = ("gt_boxes", "agent_mask", "agent_fut_traj", "agent_fut_mask")


def gather(batches: Iterable[Mapping[str, Any]], keys: tuple[str, ...]) -> dict[str, Tensor]:
    """Concatenate the given target keys over a loader (images are never kept)."""

    parts: dict[str, list[Tensor]] = {k: [] for k in keys}
    for batch in batches:
        for k in keys:
            parts[k].append(batch[k].detach().cpu())
    return {k: torch.cat(v) for k, v in parts.items()}


def plan_l2_at_steps(pred: Tensor, target: Tensor, mask: Tensor) -> dict[str, float]:
    """UniAD convention: L2 at 1 s, 2 s and 3 s (step indices 1, 3, 5) and their mean."""

    err = plan_l2_errors(pred, target)  # [N, T]
    out = {}
    for seconds in (1, 2, 3):
        i = horizon_index(seconds)
        valid = mask[:, i] > 0
        out[f"plan_l2_{seconds}s"] = float(err[valid, i].mean()) if valid.any() else float("nan")
    out["plan_l2_avg"] = sum(out[f"plan_l2_{s}s"] for s in (1, 2, 3)) / 3
    return out


def command_mean_planner(train: Mapping[str, Tensor]) -> Tensor:
    """Mean future trajectory per command over fully observed training samples: [3, T, 2]."""

    means = torch.zeros(len(COMMAND_NAMES), PLAN_STEPS, 2)
    full = train["ego_fut_mask"].min(dim=1).values > 0
    for c in range(len(COMMAND_NAMES)):
        sel = full & (train["command"] == c)
        if sel.any():
            means[c] = train["ego_fut_traj"][sel].mean(dim=0)
    return means


class BlindPlanner(nn.Module):
    """An MLP from ego status and command to the 6 waypoints: no cameras at all."""

    def __init__(self, status_dim: int, hidden: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(status_dim + len(COMMAND_NAMES), hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, PLAN_STEPS * 2),
        )

    def forward(self, status: Tensor, command: Tensor) -> Tensor:
        onehot = nn.functional.one_hot(command, len(COMMAND_NAMES)).to(status.dtype)
        return self.net(torch.cat([status, onehot], dim=-1)).view(-1, PLAN_STEPS, 2)


def fit_blind_planner(
    train: Mapping[str, Tensor], steps: int = 3000, seed: int = 0
) -> BlindPlanner:
    """Full-batch Adam on the masked L2 of the training split (inputs standardised)."""

    generator = torch.Generator().manual_seed(seed)
    status = train["ego_status"].float()
    mean, std = status.mean(0), status.std(0).clamp_min(1e-6)
    model = BlindPlanner(status.shape[1])
    for p in model.parameters():
        with torch.no_grad():
            p.copy_(torch.randn(p.shape, generator=generator) * 0.05)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    x = (status - mean) / std
    mask = train["ego_fut_mask"].unsqueeze(-1)
    for _ in range(steps):
        pred = model(x, train["command"])
        loss = (((pred - train["ego_fut_traj"]) ** 2) * mask).sum() / mask.sum().clamp_min(1)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.status_mean, model.status_std = mean, std
    return model


def constant_velocity_motion(val: Mapping[str, Tensor]) -> dict[str, float]:
    """ADE/FDE of extrapolating each real agent's true current velocity over its valid future."""

    boxes, mask = val["gt_boxes"], val["agent_mask"].bool()
    steps = val["agent_fut_traj"].shape[2]
    t = torch.arange(1, steps + 1, dtype=boxes.dtype) / KEYFRAME_HZ  # [T]
    pred = boxes[..., None, 0:2] + boxes[..., None, 7:9] * t[:, None]  # [N, A, T, 2]
    err = torch.linalg.norm(pred - val["agent_fut_traj"], dim=-1)
    fmask = val["agent_fut_mask"] * mask[..., None]
    has = fmask.sum(-1) > 0
    ade = (err * fmask).sum(-1)[has] / fmask.sum(-1)[has]
    last = (fmask.cumsum(-1) == fmask.sum(-1, keepdim=True)) & (fmask > 0)
    fde = (err * last).sum(-1)[has]
    return {"motion_cv_ade": float(ade.mean()), "motion_cv_fde": float(fde.mean())}


def baseline_report(
    train_batches: Iterable[Mapping[str, Any]], val_batches: Iterable[Mapping[str, Any]]
) -> dict[str, float]:
    """Every trivial baseline on the validation split, as one flat dict of floats."""

    train = gather(train_batches, PLAN_KEYS)
    val = gather(val_batches, PLAN_KEYS + MOTION_KEYS)
    report: dict[str, float] = {}
    means = command_mean_planner(train)
    cm = plan_l2_at_steps(means[val["command"]], val["ego_fut_traj"], val["ego_fut_mask"])
    report.update({f"command_mean_{k}": v for k, v in cm.items()})
    blind = fit_blind_planner(train)
    with torch.no_grad():
        x = (val["ego_status"].float() - blind.status_mean) / blind.status_std
        bp = plan_l2_at_steps(blind(x, val["command"]), val["ego_fut_traj"], val["ego_fut_mask"])
    report.update({f"blind_{k}": v for k, v in bp.items()})
    report.update(constant_velocity_motion(val))
    report["map_iou_all_background"] = 0.0
    report["occ_iou_all_background"] = 0.0
    return report
