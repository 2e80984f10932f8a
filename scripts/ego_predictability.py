"""How much of the ego's future a perfect perceiver of one frame could know, in this world.

A planner that saw every actor's exact state, the map, the ego's route and the simulator's own
driving rules would still miss what nothing in the frame shows: the random brake events of the
other vehicles (``agents.Actor.events``: a stop or strong slow-down at a random time). This
re-simulates the next 3 s from every keyframe of the validation scenes with the same dynamics,
with the events that have not begun yet removed, and measures the ego's planning L2 (at 1, 2,
3 s, UniAD's "at step" convention, on the ego frame's origin like ``ego_fut_traj``) against
what the ego really did:

* ``known_ongoing``: events under way at the keyframe keep their true end (their brake lights
  and duration visible): the best any single-frame planner could do here.
* ``no_events``: every event, ongoing ones too, is unknown (the braking lead is assumed to
  speed up again at once).
* ``route_only``: the ego alone on its route at its true speed, every other actor gone: what the
  map and the ego's own state tell, without any object.

Compare with the blind planner on the same split (``ma2t baselines``): ``python
scripts/ego_predictability.py [--scenes 38] [--val-scenes 8] [--seed 0]``.
"""

from __future__ import annotations

import argparse
import copy
import json

import numpy as np

from datamodules.agents import Simulation
from datamodules.spec import KEYFRAME_HZ, SAMPLES_PER_SCENE
from datamodules.world import SIM_HZ, build_scene, ego_frame_origin

PLAN_STEPS = 6  # 3 s at 2 Hz, as ``ego_fut_traj``
REPORTED = {"1s": 2, "2s": 4, "3s": 6}


def without_events(sim: Simulation, keep_ongoing: bool) -> Simulation:
    """A copy of ``sim`` in which no brake event begins after now (ongoing ones kept or ended)."""
    twin = copy.deepcopy(sim)
    now = twin.time
    for actor in twin.actors:
        actor.events = [e for e in actor.events if keep_ongoing and e[0] <= now < e[1]]
    return twin


def ego_alone(sim: Simulation) -> Simulation:
    """A simulation of the ego only, where and as fast as it is in ``sim`` now."""
    ego = copy.deepcopy(sim.actors[0])
    ego.s, ego.speed = float(sim.s[0]), float(sim.v[0])
    alone = Simulation([ego])
    alone.time = sim.time
    return alone


def rollout(sim: Simulation, keyframes: int) -> np.ndarray:
    """The ego frame's origin at each of the next ``keyframes`` keyframes: ``[keyframes, 2]``."""
    per_keyframe = round(SIM_HZ / KEYFRAME_HZ)
    out = []
    for _ in range(keyframes):
        for _ in range(per_keyframe):
            sim.step(1.0 / SIM_HZ, sim.state().xy[0])
        out.append(ego_frame_origin(sim.state()))
    return np.array(out)


def scene_errors(
    seed: int, index: int, samples: int = SAMPLES_PER_SCENE
) -> dict[str, list[np.ndarray]]:
    """Per keyframe, the oracles' ego position errors ``[PLAN_STEPS]`` (NaN past the scene)."""
    sim = build_scene(seed, index, samples).simulation
    per_keyframe = round(SIM_HZ / KEYFRAME_HZ)
    snapshots: list[dict[str, Simulation]] = []
    truth = []
    for step in range(samples * per_keyframe):
        if step % per_keyframe == 0:
            snapshots.append(
                {
                    "known_ongoing": without_events(sim, keep_ongoing=True),
                    "no_events": without_events(sim, keep_ongoing=False),
                    "route_only": ego_alone(sim),
                }
            )
            truth.append(ego_frame_origin(sim.state()))
        sim.step(1.0 / SIM_HZ, sim.state().xy[0])
    true_xy = np.array(truth)  # [samples, 2]
    errors: dict[str, list[np.ndarray]] = {name: [] for name in snapshots[0]}
    for t, twins in enumerate(snapshots):
        future = true_xy[t + 1 : t + 1 + PLAN_STEPS]
        if len(future) == 0:
            continue  # the last keyframe has no future, as in the dataset's masks
        for name, twin in twins.items():
            pred = rollout(twin, len(future))
            err = np.full(PLAN_STEPS, np.nan)
            err[: len(future)] = np.linalg.norm(pred - future, axis=1)
            errors[name].append(err)
    return errors


def report(seed: int, scenes: int, val_scenes: int) -> dict[str, float]:
    """Mean L2 at 1/2/3 s and their average per oracle over the last ``val_scenes`` scenes
    (the datamodule's ``tail`` split: scene names sort by index)."""
    collected: dict[str, list[np.ndarray]] = {}
    for index in range(scenes - val_scenes, scenes):
        for name, errs in scene_errors(seed, index).items():
            collected.setdefault(name, []).extend(errs)
    out: dict[str, float] = {}
    for name, errs in collected.items():
        table = np.stack(errs)  # [keyframes, PLAN_STEPS]
        at = {k: float(np.nanmean(table[:, step - 1])) for k, step in REPORTED.items()}
        out.update({f"{name}_plan_l2_{k}": v for k, v in at.items()})
        out[f"{name}_plan_l2_avg"] = sum(at.values()) / len(at)
    out["keyframes"] = float(len(collected["no_events"]))
    return out


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0, help="the synthetic data's seed")
    parser.add_argument("--scenes", type=int, default=38, help="scenes in the dataroot")
    parser.add_argument("--val-scenes", type=int, default=8)
    args = parser.parse_args(argv)
    if not 0 < args.val_scenes <= args.scenes:
        parser.error(f"--val-scenes must be 1 to --scenes ({args.scenes}), got {args.val_scenes}")
    result = report(args.seed, args.scenes, args.val_scenes)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
