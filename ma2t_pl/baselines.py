"""Trivial baselines a trained model must beat, computed from the targets alone.

They answer "does the model use its cameras?": a planner that sees only the ego status and the
command (the AD-MLP lesson; trained on the models' own imitation loss, its training length
picked on held-out training scenes and its figures the mean of three seeds, so the bar is a
fitted planner, not an overfitted or handicapped one), once as a plain MLP (``blind_*``) and once
as a residual on the kinematic rollout of the ego status that the models' plans are residuals
on too (``blind_prior_*``), the
per-command mean trajectory, constant-velocity extrapolation of
the *true* current velocity for motion, and all-background maps and occupancy (IoU 0).
``ma2t baselines`` prints them for the validation split of a datamodule config.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from datamodules.spec import (
    ABILITIES,
    ABILITY_NONE,
    COMMAND_NAMES,
    EGO_STATUS_FIELDS,
    KEYFRAME_HZ,
    PLAN_STEPS,
)
from ma2t_pl.metrics.planning import horizon_index, plan_l2_errors
from ma2t_pl.models.layers import kinematic_prior
from ma2t_pl.models.losses import masked_l2_loss

PLAN_KEYS = ("ego_status", "command", "ego_fut_traj", "ego_fut_mask")
BLIND_SEEDS = (0, 1, 2)
BLIND_MAX_STEPS = 3000  # the most Adam steps the held-out curve may choose
HOLDOUT_EVERY = 5  # every fifth training scene picks the blind planner's training length
MOTION_KEYS = ("gt_boxes", "agent_mask", "agent_fut_traj", "agent_fut_mask")


def gather(
    batches: Iterable[Mapping[str, Any]], keys: tuple[str, ...], optional: tuple[str, ...] = ()
) -> dict[str, Tensor]:
    """Concatenate the given target keys over a loader (images are never kept); ``optional``
    keys are kept where every batch has them (the synthetic scenario labels)."""

    parts: dict[str, list[Tensor]] = {k: [] for k in keys + optional}
    for batch in batches:
        for k in keys:
            parts[k].append(batch[k].detach().cpu())
        for k in optional:
            if k in batch:
                parts[k].append(batch[k].detach().cpu())
            else:
                parts.pop(k, None)
                optional = tuple(o for o in optional if o != k)
    return {k: torch.cat(v) for k, v in parts.items() if v}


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
    """An MLP from ego status and command to the 6 waypoints: no cameras at all.

    ``prior=True`` makes the waypoints a residual on :func:`kinematic_prior` of the ego status
    (constant acceleration and yaw rate), the structure both models' plans have with
    ``ego_status: planner``: without it a model's lead over this planner mixes what its cameras
    add with what its plan structure adds. ``status_mean`` / ``status_std`` standardise the
    inputs (set by the fit); the prior reads the raw status.
    """

    def __init__(self, status_dim: int, hidden: int = 128, prior: bool = False) -> None:
        super().__init__()
        if prior and status_dim < len(EGO_STATUS_FIELDS):
            raise ValueError(
                f"a blind planner on the kinematic prior needs the {len(EGO_STATUS_FIELDS)} ego "
                f"status fields {EGO_STATUS_FIELDS}, got status_dim={status_dim}"
            )
        self.prior = prior
        self.status_mean = torch.zeros(status_dim)
        self.status_std = torch.ones(status_dim)
        self.net = nn.Sequential(
            nn.Linear(status_dim + len(COMMAND_NAMES), hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, PLAN_STEPS * 2),
        )

    def forward(self, status: Tensor, command: Tensor) -> Tensor:
        onehot = nn.functional.one_hot(command, len(COMMAND_NAMES)).to(status.dtype)
        plan = self.net(torch.cat([status, onehot], dim=-1)).view(-1, PLAN_STEPS, 2)
        if self.prior:
            raw = status * self.status_std + self.status_mean
            plan = plan + kinematic_prior(raw[:, : len(EGO_STATUS_FIELDS)], PLAN_STEPS)
        return plan

    def plan(self, data: Mapping[str, Tensor]) -> Tensor:
        """Waypoints for raw ``ego_status`` / ``command``, standardised as in training."""
        with torch.no_grad():
            x = (data["ego_status"].float() - self.status_mean) / self.status_std
            return self(x, data["command"])


def fit_blind_planner(
    train: Mapping[str, Tensor],
    steps: int = 3000,
    seed: int = 0,
    holdout: Mapping[str, Tensor] | None = None,
    eval_every: int = 100,
    prior: bool = False,
) -> tuple[BlindPlanner, list[tuple[int, float]]]:
    """Full-batch Adam on the mean waypoint displacement of ``train`` (inputs standardised).

    The loss is the models' planning imitation term (:func:`masked_l2_loss`, the metric itself),
    not the squared error: on the default data a squared-error fit reaches 1.885 m on val
    against 1.679 m with this loss, since the rare stop-and-go samples (the worst fifth holds
    half the 3 s error) pull a mean-squared fit far more than a mean-distance one.
    With ``holdout``, also returns its mean waypoint L2 every ``eval_every`` steps
    (``(step, error)``; empty without one), the curve :func:`select_blind_steps` picks from.
    """

    generator = torch.Generator().manual_seed(seed)
    status = train["ego_status"].float()
    mean, std = status.mean(0), status.std(0)
    # a feature constant over the training samples (a privileged input slot that is always
    # filled) is only centred: dividing by its ~0 spread turns any other value at test time
    # into millions of metres
    std = torch.where(std > 1e-6, std, torch.ones_like(std))
    model = BlindPlanner(status.shape[1], prior=prior)
    for p in model.parameters():
        with torch.no_grad():
            p.copy_(torch.randn(p.shape, generator=generator) * 0.05)
    model.status_mean, model.status_std = mean, std
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    x = (status - mean) / std
    curve: list[tuple[int, float]] = []
    for step in range(1, steps + 1):
        pred = model(x, train["command"])
        loss = masked_l2_loss(pred, train["ego_fut_traj"], train["ego_fut_mask"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if holdout is not None and step % eval_every == 0:
            curve.append((step, mean_waypoint_l2(model, holdout)))
    return model, curve


def mean_waypoint_l2(model: BlindPlanner, data: Mapping[str, Tensor]) -> float:
    """Mean L2 over the valid waypoints of ``data`` (every horizon, not only 1/2/3 s)."""
    err = plan_l2_errors(model.plan(data), data["ego_fut_traj"])
    mask = data["ego_fut_mask"] > 0
    return float(err[mask].mean()) if mask.any() else float("nan")


def holdout_split(
    train: Mapping[str, Tensor], every: int = HOLDOUT_EVERY
) -> tuple[dict[str, Tensor], dict[str, Tensor]] | None:
    """``(fit, holdout)``: every ``every``-th training scene (by ``scene_index``) held out whole,
    since neighbouring samples of one scene are near copies; None with fewer than two scenes."""
    scenes = train["scene_index"]
    unique = scenes.unique(sorted=True)
    if len(unique) < 2:
        return None
    held = torch.isin(scenes, unique[::every])
    return {k: v[~held] for k, v in train.items()}, {k: v[held] for k, v in train.items()}


def select_blind_steps(
    train: Mapping[str, Tensor],
    seed: int,
    max_steps: int = BLIND_MAX_STEPS,
    eval_every: int = 100,
    prior: bool = False,
) -> int:
    """The number of Adam steps with the lowest held-out error (``max_steps`` with one scene).

    Full-batch training overfits: on the default data a squared-error fit for 3000 steps reached
    1.2 m on its training samples and 1.96-2.11 m on val, depending on the seed.
    """
    split = holdout_split(train)
    if split is None:
        return max_steps
    fit, holdout = split
    _, curve = fit_blind_planner(
        fit, max_steps, seed, holdout=holdout, eval_every=eval_every, prior=prior
    )
    finite = [(err, step) for step, err in curve if math.isfinite(err)]
    return min(finite)[1] if finite else max_steps


def blind_planner_report(
    train: Mapping[str, Tensor],
    val: Mapping[str, Tensor],
    seeds: tuple[int, ...] = BLIND_SEEDS,
    max_steps: int = BLIND_MAX_STEPS,
    prior: bool = False,
) -> dict[str, float]:
    """The blind planner's val L2 at 1/2/3 s, the mean over ``seeds``; per seed, its avg and the
    step count chosen on held-out training scenes (then trained on the whole training split).
    Keys start with ``blind_``, or ``blind_prior_`` for the planner on the kinematic prior."""
    prefix = "blind_prior" if prior else "blind"
    runs = []
    report: dict[str, float] = {}
    for seed in seeds:
        steps = select_blind_steps(train, seed, max_steps, prior=prior)
        model, _ = fit_blind_planner(train, steps, seed, prior=prior)
        plan = model.plan(val)
        run = plan_l2_at_steps(plan, val["ego_fut_traj"], val["ego_fut_mask"])
        if "ability" in val:  # the synthetic scenario labels: the same figure per ability
            for k, name in [(ABILITY_NONE, "free"), *enumerate(ABILITIES)]:
                rows = val["ability"] == k
                if rows.any():
                    group = plan_l2_at_steps(
                        plan[rows], val["ego_fut_traj"][rows], val["ego_fut_mask"][rows]
                    )
                    run[f"plan_l2_avg/{name}"] = group["plan_l2_avg"]
        runs.append(run)
        report[f"{prefix}_seed{seed}_steps"] = float(steps)
        report[f"{prefix}_seed{seed}_plan_l2_avg"] = runs[-1]["plan_l2_avg"]
    for key in runs[0]:
        report[f"{prefix}_{key}"] = sum(r[key] for r in runs) / len(runs)
    return report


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
    train_batches: Iterable[Mapping[str, Any]],
    val_batches: Iterable[Mapping[str, Any]],
    blind_max_steps: int = BLIND_MAX_STEPS,
    val_samples: int | None = None,
) -> dict[str, float]:
    """Every trivial baseline on the validation split, as one flat dict of floats.

    ``val_samples`` keeps the first validation samples only, in loader order: the samples an
    evaluation limited to its first batches sees (the ``small`` preset's 8 batches of 4), so its
    tables can be read against the blind planner on the very same samples.
    """

    train = gather(train_batches, PLAN_KEYS + ("scene_index",))
    val = gather(val_batches, PLAN_KEYS + MOTION_KEYS, optional=("ability",))
    if val_samples is not None:
        n = len(val["command"])
        if not 0 < val_samples <= n:
            raise ValueError(
                f"val_samples must be in 1..{n} (the validation split), got {val_samples}"
            )
        val = {k: v[:val_samples] for k, v in val.items()}
    report: dict[str, float] = {}
    means = command_mean_planner(train)
    cm = plan_l2_at_steps(means[val["command"]], val["ego_fut_traj"], val["ego_fut_mask"])
    report.update({f"command_mean_{k}": v for k, v in cm.items()})
    report.update(blind_planner_report(train, val, max_steps=blind_max_steps))
    report.update(blind_planner_report(train, val, max_steps=blind_max_steps, prior=True))
    report.update(constant_velocity_motion(val))
    report["map_iou_all_background"] = 0.0
    report["occ_iou_all_background"] = 0.0
    return report
