"""Motion forecasting metrics on true-positive detections: minADE, minFDE, miss rate.

Detections with ``det_scores >= score_threshold`` (default 0.3, a common operating point of
nuScenes detectors) are matched to ground-truth agents greedily by score, same class, centre
distance ``< match_distance`` (2 m) — see :mod:`ma2t_pl.metrics.matching`. For each matched agent
with at least one annotated future step, over its ``K`` modes:

* ``ADE_k`` = mean over the agent's valid steps of ``||p_kt - g_t||``; ``minADE = min_k ADE_k``;
* ``FDE_k`` = ``||p_kT - g_T||`` at the agent's last valid step ``T``; ``minFDE = min_k FDE_k``;
* a miss when the best mode by FDE ends more than ``miss_threshold`` (2 m) away, i.e.
  ``minFDE > 2``; ``MR`` = misses / matched agents.

Results are means over matched agents; ``motion_matched`` is their number (an EPA-like count of
how many agents the forecasts were judged on).

``motion_cv_min_ade`` / ``motion_cv_min_fde`` are the same errors of the constant-velocity
baseline on the same matched agents and steps: each agent's *true* current centre moved at its
*true* current velocity, ``g_0 + v t`` (``gt_boxes[..., 0:2]`` and ``[..., 7:9]``, ``t = k /
KEYFRAME_HZ``). It has neither the detector's localisation error nor its velocity error, so a
forecaster that beats it on the same agents beats an oracle-fed baseline.

``motion_cv_det_min_ade`` / ``motion_cv_det_min_fde`` move the *detected* centre at the true
velocity instead: the baseline a motion module replaces in an end-to-end stack (same perception,
oracle speed). The gap between the two baselines is what the localisation error alone costs:
for a parked car the true-centre baseline is exact, while any forecast from a detection is off
by the detection's centre error at every step.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

from datamodules.spec import KEYFRAME_HZ
from ma2t_pl.metrics.inputs import field, same_batch
from ma2t_pl.metrics.matching import greedy_center_match


def min_displacement_errors(pred: Tensor, gt: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """``(minADE [M], minFDE [M])`` for ``pred [M, K, T, 2]``, ``gt [M, T, 2]``, ``mask [M, T]``.

    Every agent must have a valid step (callers drop the others).
    """

    mask = mask.bool()
    dist = (pred - gt[:, None]).norm(dim=-1)  # [M, K, T]
    valid = mask[:, None].expand_as(dist)
    ade = torch.where(valid, dist, 0.0).sum(-1) / valid.sum(-1)
    steps = torch.arange(mask.shape[1], device=mask.device)
    last = torch.where(mask, steps, -1).amax(dim=1)  # [M]
    fde = dist.gather(2, last[:, None, None].expand(-1, dist.shape[1], 1)).squeeze(2)
    return ade.amin(dim=1), fde.amin(dim=1)


def matched_agents(
    boxes: Tensor,
    scores: Tensor,
    labels: Tensor,
    gt_boxes: Tensor,
    gt_labels: Tensor,
    agent_mask: Tensor,
    score_threshold: float = 0.3,
    match_distance: float = 2.0,
) -> tuple[Tensor, Tensor]:
    """One sample's (detection indices, agent indices) that the forecasts are judged on."""
    keep = (scores >= score_threshold).nonzero().squeeze(1)
    real = agent_mask.bool().nonzero().squeeze(1)
    match = greedy_center_match(
        boxes[keep, :2], scores[keep], labels[keep], gt_boxes[real, :2], gt_labels[real],
        match_distance,
    )  # fmt: skip
    hit = match >= 0
    return keep[hit], real[match[hit]]


class MotionMetric(Metric):
    """minADE / minFDE / miss rate over matched detections.

    ``minADE = mean_i min_k mean_{t valid} ||p_ikt - g_it||``,
    ``minFDE = mean_i min_k ||p_ikT_i - g_iT_i||``, ``MR = mean_i [minFDE_i > 2 m]``.

    Example:
        >>> m = MotionMetric()
        >>> traj = torch.zeros(1, 1, 6, 12, 2); traj[..., 0] = 3.0  # every mode 3 m to the right
        >>> out = {"det_boxes": torch.zeros(1, 1, 9), "det_scores": torch.ones(1, 1),
        ...        "det_labels": torch.zeros(1, 1, dtype=torch.long), "motion_trajs": traj}
        >>> batch = {"gt_boxes": torch.zeros(1, 1, 9), "gt_labels": torch.zeros(1, 1, dtype=torch.long),
        ...          "agent_mask": torch.ones(1, 1, dtype=torch.bool),
        ...          "agent_fut_traj": torch.zeros(1, 1, 12, 2), "agent_fut_mask": torch.ones(1, 1, 12)}
        >>> m.update(out, batch)
        >>> {k: float(v) for k, v in m.compute().items()}
        {'motion_min_ade': 3.0, 'motion_min_fde': 3.0, 'motion_miss_rate': 1.0, \
'motion_cv_min_ade': 0.0, 'motion_cv_min_fde': 0.0, 'motion_cv_det_min_ade': 0.0, \
'motion_cv_det_min_fde': 0.0, 'motion_matched': 1.0}
    """

    higher_is_better = False
    is_differentiable = False
    full_state_update = False

    def __init__(
        self,
        score_threshold: float = 0.3,
        match_distance: float = 2.0,
        miss_threshold: float = 2.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        if match_distance <= 0 or miss_threshold <= 0:
            raise ValueError("MotionMetric match_distance and miss_threshold must be positive")
        self.score_threshold = score_threshold
        self.match_distance = match_distance
        self.miss_threshold = miss_threshold
        sums = ("ade", "fde", "miss", "cv_ade", "cv_fde", "cv_det_ade", "cv_det_fde")
        for name in (*(f"{s}_sum" for s in sums), "count"):
            self.add_state(name, default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, outputs: dict[str, Any], batch: dict[str, Any]) -> None:
        boxes = field(outputs, "det_boxes", "outputs", (None, None, 9))
        scores = field(outputs, "det_scores", "outputs", (None, None))
        labels = field(outputs, "det_labels", "outputs", (None, None))
        trajs = field(outputs, "motion_trajs", "outputs", (None, None, None, None, 2))
        gt_boxes = field(batch, "gt_boxes", "batch", (None, None, 9))
        gt_labels = field(batch, "gt_labels", "batch", (None, None))
        agent_mask = field(batch, "agent_mask", "batch", (None, None)).bool()
        gt_traj = field(batch, "agent_fut_traj", "batch", (None, None, None, 2))
        gt_mask = field(batch, "agent_fut_mask", "batch", (None, None, None)) > 0.5
        same_batch(boxes, scores, labels, trajs, gt_boxes, gt_labels, agent_mask, gt_traj, gt_mask)
        if trajs.shape[1] != boxes.shape[1]:
            raise ValueError("outputs['motion_trajs'] and outputs['det_boxes'] differ in queries")
        if trajs.shape[3] != gt_traj.shape[2]:
            raise ValueError(
                f"outputs['motion_trajs'] has {trajs.shape[3]} future steps but "
                f"batch['agent_fut_traj'] has {gt_traj.shape[2]}"
            )
        preds, found, gts = [], [], []
        for b in range(boxes.shape[0]):
            det, agent = matched_agents(
                boxes[b], scores[b], labels[b], gt_boxes[b], gt_labels[b], agent_mask[b],
                self.score_threshold, self.match_distance,
            )  # fmt: skip
            preds.append(trajs[b, det])
            found.append(boxes[b, det, 0:2])
            gts.append(agent + b * agent_mask.shape[1])
        gt_index = torch.cat(gts)
        pred = torch.cat(preds).float()
        gt = gt_traj.flatten(0, 1)[gt_index].float()
        mask = gt_mask.flatten(0, 1)[gt_index]
        judged = mask.any(dim=1)
        if not judged.any():
            return
        ade, fde = min_displacement_errors(pred[judged], gt[judged], mask[judged])
        now = gt_boxes.flatten(0, 1)[gt_index][judged].float()
        t = torch.arange(1, gt.shape[1] + 1, device=now.device, dtype=now.dtype) / KEYFRAME_HZ
        shift = now[:, None, None, 7:9] * t[:, None]  # [M, 1, T, 2]
        cv_ade, cv_fde = min_displacement_errors(
            now[:, None, None, 0:2] + shift, gt[judged], mask[judged]
        )
        start = torch.cat(found).float()[judged][:, None, None]
        cv_det_ade, cv_det_fde = min_displacement_errors(start + shift, gt[judged], mask[judged])
        self.cv_ade_sum += cv_ade.sum().to(self.cv_ade_sum.dtype)
        self.cv_fde_sum += cv_fde.sum().to(self.cv_fde_sum.dtype)
        self.cv_det_ade_sum += cv_det_ade.sum().to(self.cv_det_ade_sum.dtype)
        self.cv_det_fde_sum += cv_det_fde.sum().to(self.cv_det_fde_sum.dtype)
        self.ade_sum += ade.sum().to(self.ade_sum.dtype)
        self.fde_sum += fde.sum().to(self.fde_sum.dtype)
        self.miss_sum += (fde > self.miss_threshold).sum().to(self.miss_sum.dtype)
        self.count += judged.sum().to(self.count.dtype)

    def compute(self) -> dict[str, Tensor]:
        return {
            "motion_min_ade": (self.ade_sum / self.count).float(),
            "motion_min_fde": (self.fde_sum / self.count).float(),
            "motion_miss_rate": (self.miss_sum / self.count).float(),
            "motion_cv_min_ade": (self.cv_ade_sum / self.count).float(),
            "motion_cv_min_fde": (self.cv_fde_sum / self.count).float(),
            "motion_cv_det_min_ade": (self.cv_det_ade_sum / self.count).float(),
            "motion_cv_det_min_fde": (self.cv_det_fde_sum / self.count).float(),
            "motion_matched": self.count.float(),
        }
