"""nuScenes-style detection mAP (centre-distance matching) and recall per class.

For each class ``c`` and distance threshold ``d`` in {0.5, 1, 2, 4} m, predictions of all frames are
matched greedily by score (:mod:`ma2t_pl.metrics.matching`, distance ``< d``), ranked by score, and
``AP_cd`` is the devkit's ``calc_ap``: precision is interpolated at 101 recall points
(``np.interp``, 0 beyond the highest recall), the points with recall <= 0.1 are dropped, and
``AP = mean(max(p - 0.1, 0)) / 0.9``. ``AP_c = mean_d AP_cd``; ``det_map`` is the mean of ``AP_c``
over the classes that have ground truth (the devkit averages over all ten and scores absent ones 0);
absent classes report NaN. Simplifications against the devkit: no per-class range filter, no
lidar-point filter, no cap of 500 boxes per sample, and no TP error metrics (so no NDS).

``det_recall_<class>`` is the share of ground-truth boxes matched within 2 m by detections with
``det_scores >= recall_score_threshold``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from datamodules import spec
from ma2t_pl.metrics.frames import FrameBoxes, FrameBoxesMetric
from ma2t_pl.metrics.matching import greedy_center_match

DISTANCE_THRESHOLDS: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)


def average_precision(
    scores: Tensor, is_tp: Tensor, n_gt: int, min_recall: float = 0.1, min_precision: float = 0.1
) -> float:
    """The devkit's interpolated AP of ranked predictions (``scores [N]``, ``is_tp [N]`` bool).

    Example:
        >>> # one ground truth; a false positive (0.9) ranks above the true positive (0.8):
        >>> # precision(recall) = recall / 2, so AP = mean_{r=0.11..1} max(r/2 - 0.1, 0) / 0.9
        >>> average_precision(torch.tensor([0.9, 0.8]), torch.tensor([False, True]), 1)
        0.2
    """

    if n_gt <= 0:
        raise ValueError(f"average_precision needs at least one ground-truth box, got {n_gt}")
    if not bool(is_tp.any()):
        return 0.0
    order = torch.argsort(scores, descending=True, stable=True)
    tp = is_tp[order].double().cumsum(0).numpy()
    fp = (~is_tp[order]).double().cumsum(0).numpy()
    precision = tp / (tp + fp)
    recall = tp / n_gt
    curve = np.interp(np.linspace(0, 1, 101), recall, precision, right=0)
    curve = curve[round(100 * min_recall) + 1 :] - min_precision
    return round(float(np.clip(curve, 0, None).mean()) / (1.0 - min_precision), 12)


def match_frames(
    frames: Sequence[FrameBoxes], threshold: float, min_score: float = -np.inf
) -> list[Tensor]:
    """Per frame, the matched ground-truth index of each prediction with score >= ``min_score``."""

    out = []
    for f in frames:
        keep = f.pred_score >= min_score
        out.append(
            greedy_center_match(
                f.pred_xy[keep],
                f.pred_score[keep],
                f.pred_label[keep],
                f.gt_xy,
                f.gt_label,
                threshold,
            )
        )
    return out


def detection_summary(
    frames: Sequence[FrameBoxes],
    distance_thresholds: Sequence[float] = DISTANCE_THRESHOLDS,
    recall_score_threshold: float = 0.3,
) -> dict[str, float]:
    """Per-class AP, mAP and recall at 2 m from the frames' boxes (NaN for absent classes)."""

    names = spec.DETECTION_CLASSES
    out = {f"det_{k}_{n}": float("nan") for n in names for k in ("ap", "recall")}
    out["det_map"] = float("nan")
    if not frames:
        return out
    gt_labels = torch.cat([f.gt_label for f in frames])
    pred_labels = torch.cat([f.pred_label for f in frames])
    scores = torch.cat([f.pred_score for f in frames])
    tp_at = [torch.cat([m >= 0 for m in match_frames(frames, d)]) for d in distance_thresholds]
    found = torch.cat(
        [
            torch.zeros(f.gt_label.shape[0], dtype=torch.bool).index_fill_(0, m[m >= 0], True)
            for f, m in zip(frames, match_frames(frames, 2.0, recall_score_threshold), strict=True)
        ]
    )
    present = []
    for c, name in enumerate(names):
        n_gt = int((gt_labels == c).sum())
        if n_gt == 0:
            continue
        sel = pred_labels == c
        out[f"det_ap_{name}"] = float(
            np.mean([average_precision(scores[sel], tp[sel], n_gt) for tp in tp_at])
        )
        out[f"det_recall_{name}"] = float(found[gt_labels == c].sum()) / n_gt
        present.append(out[f"det_ap_{name}"])
    out["det_map"] = float(np.mean(present)) if present else float("nan")
    return out


class DetectionMAP(FrameBoxesMetric):
    """Detection mAP over centre-distance thresholds and recall at 2 m, per class.

    ``mAP = mean_c mean_{d in D} AP_cd`` (classes with ground truth), AP as the nuScenes devkit.

    Example:
        >>> m = DetectionMAP()
        >>> out = {"det_boxes": torch.tensor([[[1.5, 0, 0, 2, 4, 1.5, 0, 0, 0]]]),
        ...        "det_scores": torch.tensor([[0.9]]), "det_labels": torch.tensor([[0]])}
        >>> batch = {"gt_boxes": torch.zeros(1, 1, 9), "gt_labels": torch.tensor([[0]]),
        ...          "gt_instance": torch.tensor([[7]]), "agent_mask": torch.tensor([[True]]),
        ...          "ego_fut_traj": torch.zeros(1, 6, 2), "ego_fut_mask": torch.ones(1, 6),
        ...          "scene_index": torch.tensor([0]), "frame_index": torch.tensor([0]),
        ...          "timestamp": torch.tensor([0])}
        >>> m.update(out, batch)
        >>> float(m.compute()["det_map"])  # 1.5 m off: a hit at 2 and 4 m only -> (0 + 0 + 1 + 1) / 4
        0.5
    """

    higher_is_better = True

    def __init__(
        self,
        distance_thresholds: Sequence[float] = DISTANCE_THRESHOLDS,
        recall_score_threshold: float = 0.3,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        if not distance_thresholds or min(distance_thresholds) <= 0:
            raise ValueError("DetectionMAP distance_thresholds must be a non-empty list of > 0 m")
        self.distance_thresholds = tuple(distance_thresholds)
        self.recall_score_threshold = recall_score_threshold

    def compute(self) -> dict[str, Tensor]:
        summary = detection_summary(
            self.frames(), self.distance_thresholds, self.recall_score_threshold
        )
        return {k: torch.tensor(v, device=self.device) for k, v in summary.items()}
