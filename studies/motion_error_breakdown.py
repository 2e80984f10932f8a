"""Where a checkpoint's motion minADE comes from: localisation, velocity, or the forecast itself.

On the matched detections that :class:`~ma2t_pl.metrics.motion.MotionMetric` judges (score >= 0.3,
same class, centre within 2 m), over the val split, it prints the mean and median of:

* ``min_ade`` / ``min_fde``: the model's forecasts (6 modes), as the metric computes them;
* ``cv_oracle_ade`` / ``cv_oracle_fde``: constant velocity from the true centre at the true
  velocity (the issue's trivial baseline, here on the same agents);
* ``cv_detected_velocity_ade``: constant velocity from the true centre at the *detected* velocity;
* ``cv_at_detected_centre_ade``: constant velocity from the *detected* centre at the true velocity
  (the metric's ``motion_cv_det_min_ade``: what the motion module replaces);
* ``min_ade_at_true_centre``: the model's forecasts moved by the localisation error, i.e. what
  minADE would be with a perfect detector centre;
* ``centre_error`` (m), ``velocity_error`` (m/s) of the detections, and the agents' true speed;
  the centre error is also split along the ray from the ego (depth) and across it.

A forecast that is worse than the oracle only through ``centre_error`` needs a better detector;
one whose ``velocity_error`` is of the order of the true speed cannot see motion (one frame).
Every figure is also printed for the standing agents (true speed below 0.5 m/s), for which the
oracle is exact, and the moving ones. A last table splits the centre error along the ray by the
agent's distance and sets it beside what one pixel of the image is worth in depth there: a point
on the ground at distance ``Z`` sits ``f h / Z`` pixels below the horizon of a camera at height
``h`` with focal length ``f``, so one pixel row spans ``Z^2 / (f h)`` metres of depth (the front
camera of ``datamodules.synthetic.rig`` at the default image size); a detector much below that at
some distance reads depth from sub-pixel cues.

    python studies/motion_error_breakdown.py --model uniad_mini --checkpoint PATH [--batches N]
        [--history 2]   # a model trained with history: 2 (and data.history: 2)
        [--split train] [--model-arg image_stride=4]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from datamodules.datamodule import NuScenesDataModule
from datamodules.samples import collate_samples
from datamodules.spec import DEFAULT_IMAGE_SIZE, KEYFRAME_HZ, SYNTHETIC_VAL_SCENES
from datamodules.synthetic.rig import camera_rig
from ma2t_pl.checkpoints import load_model_weights
from ma2t_pl.metrics.motion import matched_agents, min_displacement_errors
from ma2t_pl.models.registry import MODELS

sys.path.insert(0, str(Path(__file__).resolve().parent))

from model_args import parse_model_args  # noqa: E402

STANDING_SPEED = 0.5  # m/s: agents below it count as standing
# m from the lidar origin: the BEV grid's sides are 16-48 m away, its far corners 57.7 m
DISTANCE_BINS = (0.0, 10.0, 20.0, 32.0, 48.0, 58.0)


def depth_per_pixel_row(distance: torch.Tensor, image_size=DEFAULT_IMAGE_SIZE) -> torch.Tensor:
    """Metres of ground depth one image row spans at ``distance`` for the front camera."""
    front = next(c for c in camera_rig(tuple(image_size)) if c.channel == "CAM_FRONT")
    assert front.intrinsic is not None
    focal, height = float(front.intrinsic[1, 1]), front.translation[2]
    return distance**2 / (focal * height)


def breakdown(
    model: torch.nn.Module, batches, score_threshold: float = 0.3
) -> dict[str, torch.Tensor]:
    """Per matched agent errors, one ``[M]`` tensor per quantity (see the module docstring)."""
    rows: dict[str, list[torch.Tensor]] = {}
    with torch.no_grad():
        for batch in batches:
            out = model(batch).outputs
            for b in range(batch["img"].shape[0]):
                for name, value in _matched_errors(out, batch, b, score_threshold).items():
                    rows.setdefault(name, []).append(value)
    return {name: torch.cat(values) for name, values in rows.items()}


def _matched_errors(out, batch, b: int, score_threshold: float) -> dict[str, torch.Tensor]:
    det, agent = matched_agents(
        out["det_boxes"][b], out["det_scores"][b], out["det_labels"][b], batch["gt_boxes"][b],
        batch["gt_labels"][b], batch["agent_mask"][b], score_threshold,
    )  # fmt: skip
    mask = batch["agent_fut_mask"][b, agent] > 0.5
    judged = mask.any(dim=1)
    det, agent, mask = det[judged], agent[judged], mask[judged]
    gt = batch["agent_fut_traj"][b, agent].float()
    pred = out["motion_trajs"][b, det].float()
    truth, found = batch["gt_boxes"][b, agent].float(), out["det_boxes"][b, det].float()
    t = torch.arange(1, gt.shape[1] + 1, dtype=gt.dtype) / KEYFRAME_HZ

    def constant_velocity(velocity: torch.Tensor) -> torch.Tensor:
        return (truth[:, None, 0:2] + velocity[:, None] * t[:, None])[:, None]

    ade, fde = min_displacement_errors(pred, gt, mask)
    cv_ade, cv_fde = min_displacement_errors(constant_velocity(truth[:, 7:9]), gt, mask)
    cv_det_ade, _ = min_displacement_errors(constant_velocity(found[:, 7:9]), gt, mask)
    offset = (truth[:, :2] - found[:, :2])[:, None, None]
    at_found, _ = min_displacement_errors(constant_velocity(truth[:, 7:9]) - offset, gt, mask)
    shifted_ade, _ = min_displacement_errors(pred + offset, gt, mask)
    error = found[:, :2] - truth[:, :2]
    ray = truth[:, :2] / truth[:, :2].norm(dim=-1, keepdim=True).clamp(min=1e-6)  # from the ego
    return {
        "min_ade": ade,
        "min_fde": fde,
        "cv_oracle_ade": cv_ade,
        "cv_oracle_fde": cv_fde,
        "cv_detected_velocity_ade": cv_det_ade,
        "cv_at_detected_centre_ade": at_found,
        "min_ade_at_true_centre": shifted_ade,
        "centre_error": (truth[:, :2] - found[:, :2]).norm(dim=-1),
        "centre_error_along_ray": (error * ray).sum(-1).abs(),
        "centre_error_across_ray": (error[:, 0] * ray[:, 1] - error[:, 1] * ray[:, 0]).abs(),
        "velocity_error": (truth[:, 7:9] - found[:, 7:9]).norm(dim=-1),
        "true_speed": truth[:, 7:9].norm(dim=-1),
        "true_distance": truth[:, :2].norm(dim=-1),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", choices=sorted(MODELS), required=True)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument(
        "--dataroot", help="nuScenes dataroot (default: the embedded synthetic one)"
    )
    parser.add_argument("--version", default="v1.0-trainval", help="the dataroot's table folder")
    parser.add_argument(
        "--val-scenes", type=int, default=SYNTHETIC_VAL_SCENES, help="val scenes (the data's split)"
    )
    parser.add_argument("--batches", type=int, default=0, help="batches to use (0: all)")
    parser.add_argument(
        "--history", type=int, default=0, help="previous keyframes of a temporal model (0: none)"
    )
    parser.add_argument(
        "--split", choices=("val", "train"), default="val",
        help="train: the same figures on training samples (in order), to tell under- from overfitting",
    )  # fmt: skip
    parser.add_argument(
        "--model-arg", action="append", default=[], metavar="KEY=VALUE",
        help="another model constructor argument (YAML value), e.g. image_stride=4",
    )  # fmt: skip
    args = parser.parse_args(argv)
    try:
        extra = parse_model_args(args.model_arg)
    except ValueError as err:
        parser.error(str(err))
    model = MODELS[args.model](history=args.history, **extra)
    load_model_weights(model, args.checkpoint)
    model.eval()
    dm = NuScenesDataModule(
        args.dataroot, args.version, batch_size=4, num_workers=0, history=args.history,
        val_scenes=args.val_scenes,
    )  # fmt: skip
    dm.prepare_data()
    dm.setup("fit" if args.split == "train" else "validate")
    if args.split == "train":
        assert dm.train_set is not None
        batches = DataLoader(dm.train_set, batch_size=4, collate_fn=collate_samples)
    else:
        batches = dm.val_dataloader()
    if args.batches > 0:
        batches = (batch for i, batch in zip(range(args.batches), batches, strict=False))
    rows = breakdown(model, batches)
    print(f"{args.model} {args.checkpoint} ({args.split}): {len(rows['min_ade'])} matched agents")
    standing = rows["true_speed"] < STANDING_SPEED
    groups = {"all": torch.ones_like(standing), "standing": standing, "moving": ~standing}
    print(
        f"{'':>26}  " + "  ".join(f"{g} ({int(m.sum())}) mean / median" for g, m in groups.items())
    )
    for name, values in rows.items():
        cells = [_mean_median(values[m]) for m in groups.values()]
        print(f"{name:>26}  " + "  ".join(f"{c:>30}" for c in cells))
    print(by_distance(rows))


def by_distance(rows: dict[str, torch.Tensor]) -> str:
    """The along-ray centre error per distance bin beside one pixel row's depth there."""
    lines = [f"{'distance':>10} {'agents':>7} {'along ray (mean)':>17} {'1 px row depth':>15}"]
    dist = rows["true_distance"]
    for lo, hi in zip(DISTANCE_BINS[:-1], DISTANCE_BINS[1:], strict=True):
        sel = (dist >= lo) & (dist < hi)
        if not sel.any():
            continue
        along = rows["centre_error_along_ray"][sel].mean()
        pixel = depth_per_pixel_row(dist[sel]).mean()
        lines.append(
            f"{f'{lo:.0f}-{hi:.0f} m':>10} {int(sel.sum()):>7} {along:>15.2f} m {pixel:>13.2f} m"
        )
    return "\n".join(lines)


def _mean_median(values: torch.Tensor) -> str:
    if values.numel() == 0:
        return "-"
    return f"{values.mean():7.3f} / {values.median():7.3f}"


if __name__ == "__main__":
    main()
