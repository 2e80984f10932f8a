"""Why learned planners come to a standstill in the closed loop: the speed their plans ask for.

The closed loop's controller drives at a plan's desired speed (Bench2Drive's rule,
:func:`ma2t_pl.closed_loop.controller.desired_speed`) and brakes below 0.4 m/s. A planner
replanning at 2 Hz whose plans ask for a little less than the current speed slows down step after
step, and one that plans to stay where it stands never starts. This reads every val keyframe
with a full 3 s future and reports, by current speed, the desired speed of the expert's future
(the target) and of each planner's plan, their median ratio to the current speed, and, for a
standing ego (< 0.3 m/s), how often the expert and each planner ask for more than the brake
threshold::

    python studies/plan_speed_bias.py --ckpt runs/vanilla_uniad_mini/checkpoints/last.ckpt \
        [--ckpt ...] [--blind-planner blind_planner.pt] [--dataroot DIR --version V]
        [--val-scenes 40]

Checkpoints rebuild their own model (class and arguments recorded in them); the blind planner
is a file ``ma2t closed-loop`` wrote (``blind_planner.pt`` in its output folder).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))

from planning_headroom import add_data_arguments  # noqa: E402

from datamodules.datamodule import NuScenesDataModule  # noqa: E402
from ma2t_pl.checkpoints import load_model  # noqa: E402
from ma2t_pl.closed_loop.controller import ControllerConfig, desired_speed  # noqa: E402
from ma2t_pl.closed_loop.policies import load_blind_planner  # noqa: E402

SPEED_BINS = ((0.0, 0.3), (0.3, 3.0), (3.0, 6.0), (6.0, 40.0))  # m/s, current speed
STANDING = 0.3  # m/s
CONTROLLER = ControllerConfig()
BRAKE_SPEED = CONTROLLER.brake_speed

Planner = Callable[[Mapping[str, Tensor]], Tensor]


def desired_speeds(plans: Tensor) -> np.ndarray:
    """``[B]`` desired speed of each ``[B, 6, 2]`` plan, as the controller computes it."""
    return np.array([desired_speed(p) for p in plans.double().numpy()])


def speed_table(current: np.ndarray, wanted: Mapping[str, np.ndarray]) -> dict[str, dict]:
    """Per current-speed bin: samples, mean current speed, each source's mean desired speed and,
    in the moving bins, its median ratio to the current speed and the share of samples whose
    plan makes the controller brake at once (the speed above ``brake_ratio`` times the desired
    one, or the desired one below ``brake_speed``); for standing samples, the share of each
    source asking for more than the brake threshold."""
    table: dict[str, dict] = {}
    for lo, hi in SPEED_BINS:
        sel = (current >= lo) & (current < hi)
        row: dict[str, float] = {"samples": int(sel.sum())}
        if sel.any():
            row["current"] = float(current[sel].mean())
            for name, speeds in wanted.items():
                row[name] = float(speeds[sel].mean())
                if lo >= STANDING:
                    row[f"{name} / current"] = float(np.median(speeds[sel] / current[sel]))
                    brakes = CONTROLLER.brakes(speeds[sel], current[sel])
                    row[f"{name} brakes"] = float(brakes.mean())
        table[f"{lo:g}-{hi:g} m/s"] = row
    standing = current < STANDING
    table["standing: asks to move"] = {"samples": int(standing.sum())} | {
        name: float((speeds[standing] > BRAKE_SPEED).mean()) if standing.any() else float("nan")
        for name, speeds in wanted.items()
    }
    return table


def collect(loader, planners: Mapping[str, Planner]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Current speed and desired speeds (``expert``: the target future) of every keyframe with a
    full future."""
    current: list[np.ndarray] = []
    wanted: dict[str, list[np.ndarray]] = {"expert": [], **{n: [] for n in planners}}
    with torch.no_grad():
        for batch in loader:
            full = batch["ego_fut_mask"].bool().all(1)
            current.append(batch["ego_status"][full, 0].numpy())
            wanted["expert"].append(desired_speeds(batch["ego_fut_traj"][full]))
            for name, plan in planners.items():
                wanted[name].append(desired_speeds(plan(batch)[full]))
    return np.concatenate(current), {k: np.concatenate(v) for k, v in wanted.items()}


def main(argv: list[str] | None = None) -> dict[str, dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ckpt", action="append", default=[], type=Path, help="repeatable")
    parser.add_argument("--blind-planner", type=Path, default=None)
    add_data_arguments(parser)
    args = parser.parse_args(argv)
    if not args.ckpt and args.blind_planner is None:
        parser.error("give at least one --ckpt or --blind-planner")
    planners: dict[str, Planner] = {}
    for path in args.ckpt:
        model = load_model(path)
        name = path.parent.parent.name or path.stem  # runs/<name>/checkpoints/last.ckpt
        planners[name] = lambda batch, m=model: m(batch).outputs["plan_traj"]
    if args.blind_planner is not None:
        planners["blind"] = load_blind_planner(args.blind_planner).plan
    dm = NuScenesDataModule(
        dataroot=args.dataroot, version=args.version, val_scenes=args.val_scenes,
        batch_size=8, num_workers=0,
    )  # fmt: skip
    dm.prepare_data()
    dm.setup("validate")
    current, wanted = collect(dm.val_dataloader(), planners)
    table = speed_table(current, wanted)
    print(json.dumps(table, indent=1))
    return table


if __name__ == "__main__":
    main()
