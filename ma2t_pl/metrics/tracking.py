"""AMOTA proxy: a greedy tracker over the gathered detections, scored the nuScenes devkit's way.

At ``compute()`` time (after every rank's frames are gathered, so it is DDP-safe), the frames of
each scene are sorted by frame index and:

1. **Ego motion.** Boxes are put in a per-scene world frame (the scene's first lidar frame) by
   dead reckoning on the ground-truth ego path: between consecutive frames the ego moves to the
   previous frame's ``ego_fut_traj[0]`` and turns by twice that chord's angle from +y (exact on a
   circular arc). A gap in the frame indices is bridged with no motion.
2. **Tracking** (:class:`GreedyTracker`, CenterPoint-style): tracks move by their velocity x dt;
   detections with ``score >= det_score_threshold``, by descending score, take the nearest free
   track of their class within ``match_distance``; unmatched detections open new ids; a track
   unseen for more than ``max_age`` frames ends. As in the devkit, each box then carries its
   track's mean score.
3. **MOT matching** per class and frame, as motmetrics does for the devkit: a ground-truth
   instance keeps its previous track if still within 2 m, the rest are assigned by the Hungarian
   method on centre distance (< 2 m). An identity switch is an instance matched to another track
   id than at its previous match.
4. **AMOTA** per class (devkit ``TrackingEvaluation``): TP scores give the score thresholds at the
   recall levels ``r in linspace(0.1, 1, 40)``; at each, ``MOTAR = max(0, 1 - (IDS + FP + FN -
   (1 - R) P) / (R P))`` with ``P`` ground-truth boxes and ``R`` the recall measured there (the
   devkit's choice); unreached levels count 0. ``AMOTA`` = mean over the 40 levels; ``AMOTP`` = mean
   TP distance, unreached levels 2 m. Both are averaged over the tracking classes with ground truth.

Simplifications, hence "proxy": the tracker is ours (not the model's own track queries), ego motion
is dead-reckoned, no ground-truth interpolation or range filtering, and Hungarian runs per class.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from datamodules import spec
from ma2t_pl.metrics.frames import FrameBoxes, FrameBoxesMetric
from ma2t_pl.metrics.matching import greedy_center_match

# The devkit's tracking classes (no construction vehicle, cone or barrier).
TRACKING_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "bus",
    "trailer",
    "pedestrian",
    "motorcycle",
    "bicycle",
)
MIN_RECALL, NUM_THRESHOLDS, TP_DISTANCE, AMOTP_WORST = 0.1, 40, 2.0, 2.0
_MIN_EGO_STEP_M = 0.1


def _rotation(theta: float) -> Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s], [s, c]])


class GreedyTracker:
    """Constant-velocity tracks, greedy association by detection score (CenterPoint-style)."""

    def __init__(self, match_distance: float = 2.0, max_age: int = 3) -> None:
        if match_distance <= 0 or max_age < 0:
            raise ValueError("GreedyTracker needs match_distance > 0 and max_age >= 0")
        self.match_distance = match_distance
        self.max_age = max_age
        self.reset()

    def reset(self) -> None:
        """Forget all tracks (a new scene)."""

        self.pos = torch.zeros(0, 2)
        self.vel = torch.zeros(0, 2)
        self.label = torch.zeros(0, dtype=torch.long)
        self.ids = torch.zeros(0, dtype=torch.long)
        self.missed = torch.zeros(0, dtype=torch.long)
        self.next_id = 0

    def step(self, xy: Tensor, vel: Tensor, score: Tensor, label: Tensor, dt: float) -> Tensor:
        """Track ids ``[N]`` for this frame's detections (world frame), ``dt`` seconds later."""

        predicted = self.pos + self.vel * dt
        match = greedy_center_match(xy, score, label, predicted, self.label, self.match_distance)
        hit = match >= 0
        ids = torch.empty(xy.shape[0], dtype=torch.long)
        ids[hit] = self.ids[match[hit]]
        new = (~hit).nonzero().squeeze(1)
        ids[new] = torch.arange(self.next_id, self.next_id + new.numel())
        self.next_id += new.numel()

        seen = torch.zeros(self.ids.shape[0], dtype=torch.bool)
        seen[match[hit]] = True
        alive = ~seen & (self.missed < self.max_age)
        self.pos = torch.cat([predicted[alive], xy[hit], xy[new]])
        self.vel = torch.cat([self.vel[alive], vel[hit], vel[new]])
        self.label = torch.cat([self.label[alive], label[hit], label[new]])
        self.ids = torch.cat([self.ids[alive], ids[hit], ids[new]])
        zeros = torch.zeros(int(hit.sum()) + new.numel(), dtype=torch.long)
        self.missed = torch.cat([self.missed[alive] + 1, zeros])
        return ids


@dataclass(frozen=True)
class TrackedFrame:
    """One frame's tracked boxes and ground truth, in the scene's world frame."""

    scene: int
    track_id: Tensor  # [K]
    xy: Tensor  # [K, 2]
    score: Tensor  # [K], the track's mean score (the box's own until averaged)
    label: Tensor  # [K]
    gt_xy: Tensor  # [G, 2]
    gt_label: Tensor  # [G]
    gt_instance: Tensor  # [G]


def track_frames(
    frames: Sequence[FrameBoxes],
    det_score_threshold: float = 0.1,
    match_distance: float = 2.0,
    max_age: int = 3,
) -> list[TrackedFrame]:
    """Run the tracker over frames sorted by (scene, frame); ids are unique per scene."""

    tracker = GreedyTracker(match_distance, max_age)
    tracked: list[TrackedFrame] = []
    prev: FrameBoxes | None = None
    for f in frames:
        if prev is None or prev.scene != f.scene:
            tracker.reset()
            rot, shift, theta, dt = _rotation(0.0), torch.zeros(2), 0.0, 0.0
        else:
            dt = (f.timestamp_us - prev.timestamp_us) / 1e6
            step = prev.ego_next
            if f.frame == prev.frame + 1 and prev.ego_next_valid:
                shift = shift + rot @ step
                if float(step.norm()) >= _MIN_EGO_STEP_M:
                    theta += 2.0 * math.atan2(-float(step[0]), float(step[1]))
                    rot = _rotation(theta)
        keep = f.pred_score >= det_score_threshold
        xy = f.pred_xy[keep] @ rot.T + shift
        score, label = f.pred_score[keep], f.pred_label[keep]
        ids = tracker.step(xy, f.pred_vel[keep] @ rot.T, score, label, dt)
        tracked.append(
            TrackedFrame(
                f.scene, ids, xy, score, label, f.gt_xy @ rot.T + shift, f.gt_label, f.gt_instance
            )
        )
        prev = f
    scores: dict[tuple[int, int], list[float]] = {}
    for t in tracked:
        for i, sc in zip(t.track_id.tolist(), t.score.tolist(), strict=True):
            scores.setdefault((t.scene, i), []).append(sc)
    mean = {k: sum(v) / len(v) for k, v in scores.items()}
    return [
        replace(t, score=torch.tensor([mean[(t.scene, i)] for i in t.track_id.tolist()]))
        for t in tracked
    ]


@dataclass(frozen=True)
class MotCounts:
    """CLEAR-MOT event counts of one class at one score threshold."""

    matches: int
    false_positives: int
    misses: int
    switches: int
    distance_sum: float
    match_scores: list[float]


def mot_counts(frames: Sequence[TrackedFrame], label: int, threshold: float | None) -> MotCounts:
    """Match tracks (score >= ``threshold``; all if None) of one class to ground truth per frame."""

    matches = fps = misses = switches = 0
    dist_sum, scores = 0.0, []
    last: dict[tuple[int, int], int] = {}  # (scene, instance) -> track id of its last match
    for f in frames:
        keep = f.label == label
        if threshold is not None:
            keep &= f.score >= threshold
        gt = f.gt_label == label
        g_xy, inst = f.gt_xy[gt].double(), f.gt_instance[gt].tolist()
        t_xy, tid, tscore = f.xy[keep].double(), f.track_id[keep].tolist(), f.score[keep].tolist()
        dist = (
            torch.cdist(g_xy, t_xy).numpy()
            if len(inst) and len(tid)
            else np.zeros((len(inst), len(tid)))
        )
        valid = dist < TP_DISTANCE
        pairs: list[tuple[int, int]] = []
        free_g, free_t = set(range(len(inst))), set(range(len(tid)))
        col = {t: j for j, t in enumerate(tid)}
        for g, i in enumerate(inst):
            j = col.get(last.get((f.scene, i), -1))
            if j is not None and j in free_t and valid[g, j]:
                pairs.append((g, j))
                free_g.discard(g)
                free_t.discard(j)
        rows, cols = sorted(free_g), sorted(free_t)
        if rows and cols:
            sub = np.where(valid[np.ix_(rows, cols)], dist[np.ix_(rows, cols)], 1e9)
            for r, c in zip(*linear_sum_assignment(sub), strict=True):
                if sub[r, c] < 1e9:
                    pairs.append((rows[r], cols[c]))
        for g, j in pairs:
            key = (f.scene, inst[g])
            if key in last and last[key] != tid[j]:
                switches += 1
            last[key] = tid[j]
            dist_sum += float(dist[g, j])
            scores.append(tscore[j])
        matches += len(pairs)
        fps += len(tid) - len(pairs)
        misses += len(inst) - len(pairs)
    return MotCounts(matches, fps, misses, switches, dist_sum, scores)


def motar(counts: MotCounts, num_gt: int) -> float:
    """``max(0, 1 - (IDS + FP + FN - (1 - R) P) / (R P))``, ``R`` = measured recall; NaN if R = 0."""

    recall = counts.matches / num_gt
    if counts.matches == 0:
        return float("nan")
    errors = counts.misses + counts.switches + counts.false_positives - (1 - recall) * num_gt
    return max(0.0, 1.0 - errors / (recall * num_gt))


def recall_thresholds(match_scores: Sequence[float], num_gt: int) -> list[float]:
    """Score thresholds reaching recall ``linspace(0.1, 1, 40)`` (NaN where never reached)."""

    levels = np.linspace(MIN_RECALL, 1, NUM_THRESHOLDS).round(12)
    if not match_scores:
        return [float("nan")] * NUM_THRESHOLDS
    scores = np.sort(np.asarray(match_scores, dtype=np.float64))[::-1]
    recall = np.arange(1, len(scores) + 1) / num_gt
    thresholds = np.interp(levels, recall, scores, right=0)
    thresholds[levels > recall.max()] = np.nan
    return thresholds.tolist()


def class_amota(frames: Sequence[TrackedFrame], label: int) -> tuple[float, float] | None:
    """``(AMOTA, AMOTP)`` of one class, or None when it has no ground truth."""

    num_gt = sum(int((f.gt_label == label).sum()) for f in frames)
    if num_gt == 0:
        return None
    motars, motps = [], []
    cache: dict[float, tuple[float, float]] = {}
    for thr in recall_thresholds(mot_counts(frames, label, None).match_scores, num_gt):
        if math.isnan(thr):
            motars.append(0.0)
            motps.append(AMOTP_WORST)
            continue
        if thr not in cache:
            counts = mot_counts(frames, label, thr)
            value = motar(counts, num_gt)
            motp = counts.distance_sum / counts.matches if counts.matches else AMOTP_WORST
            cache[thr] = (0.0 if math.isnan(value) else value, motp)
        motars.append(cache[thr][0])
        motps.append(cache[thr][1])
    return float(np.mean(motars)), float(np.mean(motps))


def tracking_summary(
    frames: Sequence[TrackedFrame], classes: Sequence[str] = TRACKING_CLASSES
) -> dict[str, float]:
    """``track_amota`` and ``track_amotp`` averaged over the classes with ground truth."""

    per_class = [class_amota(frames, spec.DETECTION_CLASSES.index(c)) for c in classes]
    present = [v for v in per_class if v is not None]
    if not present:
        return {"track_amota": float("nan"), "track_amotp": float("nan")}
    return {
        "track_amota": float(np.mean([a for a, _ in present])),
        "track_amotp": float(np.mean([p for _, p in present])),
    }


class TrackingAMOTA(FrameBoxesMetric):
    """AMOTA proxy (and AMOTP) of a greedy tracker run on the model's detections.

    ``AMOTA = mean_c (1 / 40) sum_r MOTAR_c(r)``, see the module docstring for every step.

    Example:
        >>> m = TrackingAMOTA()
        >>> out = {"det_boxes": torch.zeros(1, 1, 9), "det_scores": torch.ones(1, 1),
        ...        "det_labels": torch.zeros(1, 1, dtype=torch.long)}
        >>> batch = {"gt_boxes": torch.zeros(1, 1, 9), "gt_labels": torch.zeros(1, 1, dtype=torch.long),
        ...          "gt_instance": torch.zeros(1, 1, dtype=torch.long),
        ...          "agent_mask": torch.ones(1, 1, dtype=torch.bool),
        ...          "ego_fut_traj": torch.zeros(1, 6, 2), "ego_fut_mask": torch.ones(1, 6),
        ...          "scene_index": torch.tensor([0]), "timestamp": torch.tensor([0])}
        >>> for k in range(3):
        ...     m.update(out, {**batch, "frame_index": torch.tensor([k]),
        ...                    "timestamp": torch.tensor([500_000 * k])})
        >>> float(m.compute()["track_amota"])  # one car tracked perfectly over 3 frames
        1.0
    """

    higher_is_better = True

    def __init__(
        self,
        det_score_threshold: float = 0.1,
        match_distance: float = 2.0,
        max_age: int = 3,
        classes: Sequence[str] = TRACKING_CLASSES,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        unknown = [c for c in classes if c not in spec.DETECTION_CLASSES]
        if unknown:
            raise ValueError(f"TrackingAMOTA classes {unknown} are not in spec.DETECTION_CLASSES")
        if match_distance <= 0 or max_age < 0:
            raise ValueError("TrackingAMOTA needs match_distance > 0 and max_age >= 0")
        self.det_score_threshold = det_score_threshold
        self.match_distance = match_distance
        self.max_age = max_age
        self.classes = tuple(classes)

    def compute(self) -> dict[str, Tensor]:
        tracked = track_frames(
            self.frames(), self.det_score_threshold, self.match_distance, self.max_age
        )
        summary = tracking_summary(tracked, self.classes)
        return {k: torch.tensor(v, device=self.device) for k, v in summary.items()}
