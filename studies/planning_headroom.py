"""How much a planner can gain over the blind one on this data when it *knows* what is ahead.

The blind planner of ``ma2t baselines`` (ego status + command) is refitted here with privileged
inputs taken from the targets, never from a model, by the same protocol (training length picked
on held-out training scenes, mean of three seeds):

* ``blind``: ego status + command (the baseline itself);
* ``lead``: plus the nearest true agent in a straight corridor ahead of the ego (centre within
  ``LANE_HALF_WIDTH`` of the ego's heading line and ``REACH`` metres ahead): its gap and its
  speed along the ego's heading, and whether there is one;
* ``lead_future``: plus that agent's true positions over the next 3 s (a cheat: no planner can
  know them; it bounds what predicting the lead perfectly would be worth);
* ``agents``: plus the ``NEAREST_AGENTS`` true agents nearest to the ego, wherever they are
  (position, velocity, presence; nearest first): all a perfect detector and tracker would
  give a planner, in a form a small MLP can read;
* ``stop_line``: plus the next stop line on the route (its distance ahead) and what it demands
  now (red light, stop sign), from the synthetic expansion: what reading the lights and signs
  perfectly would give; ``stop_line_lead``: that and ``lead``.

What a frame of the world holds is measured by ``studies/ego_predictability.py`` (nearly all
of the ego's future); these fits measure how much of it a planner learns from the training
scenes at hand::

    python studies/planning_headroom.py [--dataroot DIR --version v1.0-mini] [--val-scenes 40]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Mapping

import torch
from torch import Tensor

from datamodules.datamodule import NuScenesDataModule
from datamodules.spec import PLAN_STEPS, SYNTHETIC_VAL_SCENES
from ma2t_pl.baselines import BLIND_MAX_STEPS, BLIND_SEEDS, PLAN_KEYS, blind_planner_report, gather

LANE_HALF_WIDTH = 1.8  # metres either side of the ego's heading line (lidar x)
REACH = 60.0  # metres ahead (lidar y)
NEAREST_AGENTS = 8
LEAD_KEYS = ("gt_boxes", "agent_mask", "agent_fut_traj", "agent_fut_mask")
STOP_KEYS = ("stop_line", "stop_rule")


def nearest_lead(boxes: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Index of the nearest agent ahead in the corridor, ``[N]``, and whether one exists."""
    x, y = boxes[..., 0], boxes[..., 1]
    inside = mask.bool() & (x.abs() < LANE_HALF_WIDTH) & (y > 0) & (y < REACH)
    gap, index = torch.where(inside, y, torch.full_like(y, float("inf"))).min(dim=1)
    return index, torch.isfinite(gap)


def lead_features(data: Mapping[str, Tensor]) -> Tensor:
    """``[N, 3]``: gap / REACH, speed along the ego heading (vy), presence (0 rows if none)."""
    index, present = nearest_lead(data["gt_boxes"], data["agent_mask"])
    lead = data["gt_boxes"][torch.arange(len(index)), index]
    feats = torch.stack([lead[:, 1] / REACH, lead[:, 8], torch.ones_like(lead[:, 1])], dim=1)
    return feats * present[:, None]


def nearest_agents_features(data: Mapping[str, Tensor], k: int = NEAREST_AGENTS) -> Tensor:
    """``[N, 5 k]``: the ``k`` nearest true agents, nearest first: x / REACH, y / REACH, vx, vy
    and presence (all zero for an absent slot)."""
    boxes, mask = data["gt_boxes"], data["agent_mask"].bool()
    dist = torch.where(mask, boxes[..., :2].norm(dim=-1), torch.full_like(boxes[..., 0], 1e9))
    if dist.shape[1] < k:  # fewer agent slots than k: pad with absent ones
        pad = k - dist.shape[1]
        dist = torch.nn.functional.pad(dist, (0, pad), value=1e9)
        boxes = torch.nn.functional.pad(boxes, (0, 0, 0, pad))
        mask = torch.nn.functional.pad(mask, (0, pad))
    order = dist.argsort(dim=1)[:, :k]
    picked = boxes.gather(1, order[..., None].expand(-1, -1, boxes.shape[-1]))
    present = mask.gather(1, order).to(boxes.dtype)
    feats = torch.cat(
        [picked[..., :2] / REACH, picked[..., 7:9], torch.ones_like(present)[..., None]], dim=-1
    )
    return (feats * present[..., None]).flatten(1)


def lead_future_features(data: Mapping[str, Tensor]) -> Tensor:
    """``[N, 3 * PLAN_STEPS]``: the lead's true (x, y) / REACH over the plan horizon and its mask."""
    index, present = nearest_lead(data["gt_boxes"], data["agent_mask"])
    rows = torch.arange(len(index))
    mask = data["agent_fut_mask"][rows, index, :PLAN_STEPS] * present[:, None]
    future = data["agent_fut_traj"][rows, index, :PLAN_STEPS] * mask[..., None] / REACH
    return torch.cat([future.flatten(1), mask], dim=1)


def stop_line_features(data: Mapping[str, Tensor]) -> Tensor:
    """``[N, 3]``: the next stop line's distance ahead / REACH (0 if none) and one-hot what it
    demands now (red light, stop sign)."""
    line = data["stop_line"]
    present = line.abs().sum(dim=(1, 2)) > 0
    ahead = torch.where(present, line[..., 1].mean(dim=1) / REACH, torch.zeros_like(line[:, 0, 1]))
    rule = data["stop_rule"]
    return torch.stack([ahead, (rule == 1).to(line.dtype), (rule == 2).to(line.dtype)], dim=1)


PRIVILEGED_INPUTS: dict[str, Callable[[Mapping[str, Tensor]], Tensor]] = {
    "blind": lambda d: d["ego_status"],
    "lead": lambda d: torch.cat([d["ego_status"], lead_features(d)], dim=1),
    "lead_future": lambda d: torch.cat(
        [d["ego_status"], lead_features(d), lead_future_features(d)], dim=1
    ),
    "agents": lambda d: torch.cat([d["ego_status"], nearest_agents_features(d)], dim=1),
    "stop_line": lambda d: torch.cat([d["ego_status"], stop_line_features(d)], dim=1),
    "stop_line_lead": lambda d: torch.cat(
        [d["ego_status"], stop_line_features(d), lead_features(d)], dim=1
    ),
}


def fit_planners(
    train: Mapping[str, Tensor],
    val: Mapping[str, Tensor],
    inputs: Mapping[str, Callable[[Mapping[str, Tensor]], Tensor]],
    seeds: tuple[int, ...] = BLIND_SEEDS,
    max_steps: int = BLIND_MAX_STEPS,
) -> dict[str, float]:
    """Val planning L2 avg (mean over ``seeds``) of the blind protocol fitted on each of
    ``inputs`` (name -> the features standing in for ``ego_status``)."""
    report: dict[str, float] = {}
    for name, features in inputs.items():
        fit = {**train, "ego_status": features(train)}
        judged = {**val, "ego_status": features(val)}
        report[name] = blind_planner_report(fit, judged, seeds, max_steps)["blind_plan_l2_avg"]
    return report


def headroom_report(
    train: Mapping[str, Tensor],
    val: Mapping[str, Tensor],
    seeds: tuple[int, ...] = BLIND_SEEDS,
    max_steps: int = BLIND_MAX_STEPS,
) -> dict[str, float]:
    """Val planning L2 avg of each privileged planner (mean over ``seeds``) and its gain."""
    fitted = fit_planners(train, val, PRIVILEGED_INPUTS, seeds, max_steps)
    report = {f"{name}_plan_l2_avg": value for name, value in fitted.items()}
    for name in PRIVILEGED_INPUTS:
        if name == "blind":
            continue
        report[f"{name}_vs_blind"] = report[f"{name}_plan_l2_avg"] / report["blind_plan_l2_avg"] - 1
    return report


def add_data_arguments(parser: argparse.ArgumentParser) -> None:
    """The dataroot options of the planning studies (default: the embedded synthetic data)."""
    parser.add_argument("--dataroot", default=None, help="nuScenes dataroot (default: synthetic)")
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--val-scenes", type=int, default=SYNTHETIC_VAL_SCENES)


def load_splits(
    args: argparse.Namespace, train_keys: tuple[str, ...], val_keys: tuple[str, ...]
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """The training split's ``train_keys`` (with ``scene_index``) and the val split's
    ``val_keys``, gathered from the datamodule of :func:`add_data_arguments`' options."""
    dm = NuScenesDataModule(
        dataroot=args.dataroot, version=args.version, val_scenes=args.val_scenes,
        num_workers=0, batch_size=32,
    )  # fmt: skip
    dm.prepare_data()
    dm.setup("fit")
    train = gather(dm.train_dataloader(), (*train_keys, "scene_index"))
    return train, gather(dm.val_dataloader(), val_keys)


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_data_arguments(parser)
    keys = PLAN_KEYS + LEAD_KEYS + STOP_KEYS
    train, val = load_splits(parser.parse_args(argv), keys, keys)
    report = headroom_report(train, val)
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
