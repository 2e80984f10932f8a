"""Open-loop planning metrics: L2 to the expert trajectory and ego-box collision rate.

Both are kept per future step (``spec.PLAN_STEPS`` steps at ``spec.KEYFRAME_HZ``) as sums and
counts, so the two published conventions come from the same state:

* ``"at"`` (UniAD, the default): the value *at* the step, 1 s / 2 s / 3 s = indices 1 / 3 / 5.
* ``"upto"`` (ST-P3 / VAD): the mean of the per-step values of all steps *up to* the horizon.

Keys name the convention: ``plan_l2_at_1s`` ... ``plan_l2_at_avg``, ``plan_col_at_1s`` ...
(``upto`` likewise); ``avg`` is the mean of the 1/2/3 s values. A sample counts at a step only
where ``ego_fut_mask`` is 1 there; a per-step value is the mean over those samples.

The ego box (``spec.EGO_WIDTH`` x ``spec.EGO_LENGTH``, centred on the waypoint) is heading along
the planned direction of travel (from the previous waypoint, the first from the origin; +y,
forward, before the ego moves; a step shorter than 1 cm keeps the last heading). It collides
when it overlaps (separating-axis test, touching counts) any valid ground-truth agent box at that
step, placed at ``agent_fut_traj`` with ``agent_fut_yaw`` and the agent's size from ``gt_boxes``.
Unlike ST-P3, steps where the expert itself collides are not excluded.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Literal

import torch
from torch import Tensor
from torchmetrics import Metric

from datamodules import spec
from ma2t_pl.metrics.inputs import field, same_batch

Convention = Literal["at", "upto", "both"]
HORIZONS_S: tuple[int, ...] = (1, 2, 3)
_MIN_STEP_M = 0.01


def horizon_index(seconds: float) -> int:
    """Index of the future step at ``seconds`` (0.5 s -> 0 at 2 Hz)."""

    return round(seconds * spec.KEYFRAME_HZ) - 1


def ego_headings(plan: Tensor) -> Tensor:
    """Yaw ``[B, T]`` of the ego's direction of travel along ``plan [B, T, 2]`` (lidar frame)."""

    prev = torch.zeros_like(plan[:, 0])
    yaw = torch.full_like(plan[:, 0, 0], math.pi / 2)  # forward = +y
    out = []
    for t in range(plan.shape[1]):
        step = plan[:, t] - prev
        moved = step.norm(dim=-1) >= _MIN_STEP_M
        yaw = torch.where(moved, torch.atan2(step[:, 1], step[:, 0]), yaw)
        out.append(yaw)
        prev = plan[:, t]
    return torch.stack(out, dim=1)


def box_corners(center: Tensor, yaw: Tensor, width: Tensor, length: Tensor) -> Tensor:
    """Corners ``[..., 4, 2]`` of rectangles with the length axis at ``yaw`` from +x."""

    u = torch.stack([yaw.cos(), yaw.sin()], dim=-1) * (length / 2)[..., None]
    v = torch.stack([-yaw.sin(), yaw.cos()], dim=-1) * (width / 2)[..., None]
    signs = center.new_tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    return center[..., None, :] + signs[:, :1] * u[..., None, :] + signs[:, 1:] * v[..., None, :]


def boxes_overlap(a: Tensor, b: Tensor) -> Tensor:
    """Whether rectangles with corners ``a`` and ``b`` (``[..., 4, 2]``) overlap or touch.

    Separating axis theorem: two convex polygons are disjoint iff their projections are disjoint
    on one of the edge normals; for rectangles those are the two edge directions of each.
    """

    axes = torch.cat([a[..., 1:3, :] - a[..., 0:2, :], b[..., 1:3, :] - b[..., 0:2, :]], dim=-2)
    pa = torch.einsum("...ck,...ak->...ac", a, axes)  # [..., 4 axes, 4 corners]
    pb = torch.einsum("...ck,...ak->...ac", b, axes)
    apart = (pa.amax(-1) < pb.amin(-1)) | (pb.amax(-1) < pa.amin(-1))
    return ~apart.any(dim=-1)


def plan_l2_errors(plan: Tensor, gt: Tensor) -> Tensor:
    """Euclidean distance ``[B, T]`` between planned and expert waypoints."""

    return (plan - gt).norm(dim=-1)


def plan_collisions(
    plan: Tensor, agent_xy: Tensor, agent_yaw: Tensor, agent_wl: Tensor, agent_valid: Tensor
) -> Tensor:
    """Whether the ego box collides with any agent, ``[B, T]``.

    Args:
        plan: ``[B, T, 2]`` planned waypoints.
        agent_xy, agent_yaw: ``[B, A, T, 2]`` and ``[B, A, T]`` agent poses at the same steps.
        agent_wl: ``[B, A, 2]`` agent width and length; agent_valid ``[B, A, T]`` bool.
    """

    ego_yaw = ego_headings(plan)
    ego = box_corners(
        plan,
        ego_yaw,
        torch.full_like(ego_yaw, spec.EGO_WIDTH),
        torch.full_like(ego_yaw, spec.EGO_LENGTH),
    )
    width = agent_wl[..., 0, None].expand_as(agent_yaw)
    length = agent_wl[..., 1, None].expand_as(agent_yaw)
    agents = box_corners(agent_xy, agent_yaw, width, length)  # [B, A, T, 4, 2]
    hit = boxes_overlap(ego[:, None].expand_as(agents), agents) & agent_valid
    return hit.any(dim=1)


def plan_step_errors(
    outputs: Mapping[str, Any], batch: Mapping[str, Any]
) -> tuple[Tensor, Tensor, Tensor]:
    """Per sample and step ``[B, T]``: the L2 error (m), the ego-box collision and the target mask.

    Reads ``outputs["plan_traj"]`` and the batch's ego future and agent fields (checked).
    """

    t = spec.PLAN_STEPS
    plan = field(outputs, "plan_traj", "outputs", (None, t, 2)).float()
    gt = field(batch, "ego_fut_traj", "batch", (None, t, 2)).float()
    mask = field(batch, "ego_fut_mask", "batch", (None, t)) > 0.5
    boxes = field(batch, "gt_boxes", "batch", (None, None, 9)).float()
    agent_mask = field(batch, "agent_mask", "batch", (None, None)).bool()
    fut_xy = field(batch, "agent_fut_traj", "batch", (None, None, None, 2)).float()
    fut_yaw = field(batch, "agent_fut_yaw", "batch", (None, None, None)).float()
    fut_mask = field(batch, "agent_fut_mask", "batch", (None, None, None)) > 0.5
    same_batch(plan, gt, mask, boxes, agent_mask, fut_xy, fut_yaw, fut_mask)
    if fut_xy.shape[2] < t:
        raise ValueError(f"batch['agent_fut_traj'] needs at least {t} future steps")
    valid = fut_mask[:, :, :t] & agent_mask[:, :, None]
    hits = plan_collisions(plan, fut_xy[:, :, :t], fut_yaw[:, :, :t], boxes[..., 3:5], valid)
    return plan_l2_errors(plan, gt), hits, mask


def planning_summary(
    l2_sum: Tensor, collision_sum: Tensor, count: Tensor, convention: Convention = "at"
) -> dict[str, Tensor]:
    """Named results from per-step sums ``[T]`` and sample counts ``[T]`` (NaN where count is 0)."""

    l2_step = l2_sum / count
    col_step = collision_sum / count
    names = ("at", "upto") if convention == "both" else (convention,)
    out: dict[str, Tensor] = {}
    for name in names:
        for metric, per_step in (("l2", l2_step), ("col", col_step)):
            values = []
            for s in HORIZONS_S:
                k = horizon_index(s)
                v = per_step[k] if name == "at" else per_step[: k + 1].nanmean()
                out[f"plan_{metric}_{name}_{s}s"] = v
                values.append(v)
            out[f"plan_{metric}_{name}_avg"] = torch.stack(values).mean()
    return out


class PlanningMetric(Metric):
    """Planning L2 (m) and collision rate at 1 / 2 / 3 s.

    ``L2_k = sum_b m_bk ||p_bk - g_bk|| / sum_b m_bk`` per step k (mask m = ``ego_fut_mask``);
    ``"at"`` reports ``L2_k`` at k = 1, 3, 5, ``"upto"`` reports ``mean_{j <= k} L2_j``; collision
    rate likewise with the 0/1 collision of the ego box at step k in place of the distance.

    Example:
        >>> m = PlanningMetric()
        >>> plan = torch.zeros(1, 6, 2); plan[0, :, 1] = torch.arange(1.0, 7.0)
        >>> gt = plan.clone(); gt[0, :, 0] = 1.0
        >>> batch = {"ego_fut_traj": gt, "ego_fut_mask": torch.ones(1, 6),
        ...          "gt_boxes": torch.zeros(1, 0, 9), "agent_mask": torch.zeros(1, 0, dtype=bool),
        ...          "agent_fut_traj": torch.zeros(1, 0, 12, 2), "agent_fut_yaw": torch.zeros(1, 0, 12),
        ...          "agent_fut_mask": torch.zeros(1, 0, 12)}
        >>> m.update({"plan_traj": plan}, batch)
        >>> float(m.compute()["plan_l2_at_3s"])
        1.0
    """

    higher_is_better = False
    is_differentiable = False
    full_state_update = False

    def __init__(self, convention: Convention = "at", **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if convention not in ("at", "upto", "both"):
            raise ValueError(
                f"{type(self).__name__} convention must be 'at', 'upto' or 'both', "
                f"got {convention!r}"
            )
        self.convention = convention
        zeros = torch.zeros(*self.state_shape(), spec.PLAN_STEPS, dtype=torch.float64)
        self.add_state("l2_sum", default=zeros.clone(), dist_reduce_fx="sum")
        self.add_state("collision_sum", default=zeros.clone(), dist_reduce_fx="sum")
        self.add_state("count", default=zeros.clone(), dist_reduce_fx="sum")

    def state_shape(self) -> tuple[int, ...]:
        """The leading shape of the per-step sums: none here, one row per group in a subclass."""
        return ()

    def update(self, outputs: dict[str, Any], batch: dict[str, Any]) -> None:
        l2, hits, mask = plan_step_errors(outputs, batch)
        self.l2_sum += torch.where(mask, l2, 0.0).sum(0).to(self.l2_sum.dtype)
        self.collision_sum += (hits & mask).sum(0).to(self.collision_sum.dtype)
        self.count += mask.sum(0).to(self.count.dtype)

    def compute(self) -> dict[str, Tensor]:
        out = planning_summary(self.l2_sum, self.collision_sum, self.count, self.convention)
        return {k: v.float() for k, v in out.items()}
