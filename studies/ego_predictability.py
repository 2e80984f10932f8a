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

A model-based planner (PDM-style: the IDM along the ego's own route, behind the one obstacle
it sees) knows less than the re-simulation: only the obstacle the ego's driver reacts to now
(free gap, speed along the route; ``agents.Simulation.obstacles``), not how that obstacle or the
rest of the traffic will move, and not the ego's desired speed, which it reads back from the
ego's acceleration (the CAN bus's) by inverting the IDM (:func:`desired_speed`):

* ``one_lead``: the obstacle keeps its speed; ``one_lead_accel``: it keeps its acceleration
  (over the last 0.1 s, as a tracker would give it);
* ``one_lead_noise_<g>m_<v>mps`` (``--perception-noise g:v,...``): ``one_lead`` with the gap
  and the obstacle's speed perceived with Gaussian errors of ``g`` m and ``v`` m/s, everything
  else exact: how precise a camera model's perception must be for such a planner to pay.

Compare with the blind planner on the same split (``ma2t baselines``): ``python
studies/ego_predictability.py [--scenes 56] [--val-scenes 8] [--seed 0]
[--perception-noise 0.4:1.0,0.85:1.9]``.
"""

from __future__ import annotations

import argparse
import copy
import json
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from datamodules.spec import KEYFRAME_HZ, SAMPLES_PER_SCENE, SYNTHETIC_SCENES
from datamodules.synthetic.agents import Simulation
from datamodules.synthetic.driver_model import (
    IDM_MAX_ACCEL,
    IDM_MIN_GAP,
    idm_acceleration,
    idm_desired_gap,
)
from datamodules.synthetic.world import EGO_REAR_AXLE, SIM_HZ, build_scene, ego_frame_origin

PLAN_STEPS = 6  # 3 s at 2 Hz, as ``ego_fut_traj``
REPORTED = {"1s": 2, "2s": 4, "3s": 6}
MAX_DESIRED_SPEED = 30.0  # m/s: what the inversion assumes when the ego is not speeding up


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


def desired_speed(speed: float, accel: float, gap: float, lead_speed: float) -> float:
    """The desired speed under which the IDM accelerates by ``accel`` now: ``(v / v0)^4 =
    1 - a / a_max - (s* / gap)^2``; ``MAX_DESIRED_SPEED`` when that gives none (standing,
    braking hard), which is what a free road's ``(v / v0)^4 ~ 0`` says anyway."""
    s_star = float(idm_desired_gap(np.array(speed), np.array(lead_speed)))
    interaction = (max(s_star, IDM_MIN_GAP) / max(gap, 0.1)) ** 2 if np.isfinite(gap) else 0.0
    ratio = 1.0 - accel / IDM_MAX_ACCEL - interaction
    if speed < 0.5 or ratio < 0.05:
        return MAX_DESIRED_SPEED
    return float(np.clip(speed / ratio**0.25, 1.0, MAX_DESIRED_SPEED))


@dataclass(frozen=True)
class LeadView:
    """What a one-obstacle planner perceives at a keyframe (the ego's own state is exact)."""

    s: float  # the ego's arc length on its route
    speed: float
    accel: float  # the CAN bus's: over the next simulation step
    gap: float  # free gap to the obstacle, inf when the corridor is clear
    lead_speed: float  # along the ego's route
    lead_accel: float


def idm_distances(
    view: LeadView,
    keyframes: int,
    lead_accel: bool,
    speed_limit: Callable[[float], float] | None = None,
) -> np.ndarray:
    """Metres the ego covers by each of the next ``keyframes`` keyframes driving the IDM behind
    ``view``'s obstacle, which keeps its speed (or its acceleration), towards the desired speed
    read back from ``view`` (capped by ``speed_limit(metres covered)`` when given)."""
    v0 = desired_speed(view.speed, view.accel, view.gap, view.lead_speed)
    v, gap, lead_v, covered = view.speed, view.gap, view.lead_speed, 0.0
    lead_a = view.lead_accel if lead_accel else 0.0
    per_keyframe, dt = round(SIM_HZ / KEYFRAME_HZ), 1.0 / SIM_HZ
    out = []
    for step in range(keyframes * per_keyframe):
        v_des = v0 if speed_limit is None else max(min(v0, speed_limit(covered)), 0.05)
        acc = float(idm_acceleration(np.array(v), np.array(v_des), np.array(gap), np.array(lead_v)))
        new_v = max(v + acc * dt, 0.0)
        new_lead_v = max(lead_v + lead_a * dt, 0.0)
        covered += (v + new_v) / 2 * dt
        gap += (lead_v + new_lead_v) / 2 * dt - (v + new_v) / 2 * dt  # inf stays inf
        v, lead_v = new_v, new_lead_v
        if (step + 1) % per_keyframe == 0:
            out.append(covered)
    return np.array(out)


def follow_lead(sim: Simulation, view: LeadView, keyframes: int, lead_accel: bool) -> np.ndarray:
    """The ego frame's origin at the next ``keyframes`` keyframes when the ego drives
    :func:`idm_distances` along its route, the route's curve speed limits included:
    ``[keyframes, 2]``."""
    route = sim.path_index[:1]

    def limit(covered: float) -> float:
        return float(sim._lookup(route, np.array([view.s + covered]))[2][0])

    s = view.s + idm_distances(view, keyframes, lead_accel, limit)
    xy, yaw = sim.path_pose(np.zeros(len(s), dtype=np.int64), s)
    return xy - EGO_REAR_AXLE * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)


def lead_view(sim: Simulation, previous_speed: np.ndarray, ego_accel: float) -> LeadView:
    """The ego's obstacle now, its acceleration from ``previous_speed`` (0.1 s ago: a tracker
    sees only the past); ``ego_accel`` is the CAN bus's (``recording.can_bus``: over the next step)."""
    state = sim.state()
    gap, lead_speed, blocker = sim.obstacles(state)  # the ego is vehicle 0
    lead_accel = 0.0
    if blocker[0] >= 0:
        b = int(blocker[0])
        along = np.cos(state.yaw[b] - state.yaw[0])
        lead_accel = float((sim.v[b] - previous_speed[b]) * SIM_HZ * along)
    return LeadView(
        float(sim.s[0]), float(sim.v[0]), ego_accel, float(gap[0]), float(lead_speed[0]),
        lead_accel,
    )  # fmt: skip


def perceived(view: LeadView, gap_sd: float, speed_sd: float, rng: np.random.Generator) -> LeadView:
    """``view`` with Gaussian errors on the obstacle's gap and speed (none on a clear road)."""
    if not np.isfinite(view.gap):
        return view
    gap = max(view.gap + gap_sd * rng.standard_normal(), 0.1)
    lead_speed = max(view.lead_speed + speed_sd * rng.standard_normal(), 0.0)
    return replace(view, gap=gap, lead_speed=lead_speed)


def noise_name(gap_sd: float, speed_sd: float) -> str:
    return f"one_lead_noise_{gap_sd:g}m_{speed_sd:g}mps"


def scene_errors(
    seed: int,
    index: int,
    samples: int = SAMPLES_PER_SCENE,
    perception_noise: tuple[tuple[float, float], ...] = (),
) -> dict[str, list[np.ndarray]]:
    """Per keyframe, the oracles' ego position errors ``[PLAN_STEPS]`` (NaN past the scene);
    the perception errors are drawn from a generator of ``(seed, index)``, so reproducible."""
    sim = build_scene(seed, index, samples).simulation
    rng = np.random.default_rng([seed, index, 1])
    per_keyframe = round(SIM_HZ / KEYFRAME_HZ)
    snapshots: list[dict[str, Simulation]] = []
    views: list[dict[str, tuple[LeadView, bool]]] = []
    truth = []
    previous_speed = sim.v.copy()  # the scene starts at its initial speeds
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
            next_step = copy.deepcopy(sim)
            next_step.step(1.0 / SIM_HZ, next_step.state().xy[0])  # the CAN bus's acceleration
            view = lead_view(sim, previous_speed, float((next_step.v[0] - sim.v[0]) * SIM_HZ))
            views.append(
                {"one_lead": (view, False), "one_lead_accel": (view, True)}
                | {
                    noise_name(g, v): (perceived(view, g, v, rng), False)
                    for g, v in perception_noise
                }
            )
        previous_speed = sim.v.copy()
        sim.step(1.0 / SIM_HZ, sim.state().xy[0])
    true_xy = np.array(truth)  # [samples, 2]
    errors: dict[str, list[np.ndarray]] = {name: [] for name in snapshots[0] | views[0]}
    for t, (twins, seen) in enumerate(zip(snapshots, views, strict=True)):
        future = true_xy[t + 1 : t + 1 + PLAN_STEPS]
        if len(future) == 0:
            continue  # the last keyframe has no future, as in the dataset's masks
        predictions = {name: rollout(twin, len(future)) for name, twin in twins.items()}
        for name, (view, accel) in seen.items():
            predictions[name] = follow_lead(sim, view, len(future), accel)
        for name, pred in predictions.items():
            err = np.full(PLAN_STEPS, np.nan)
            err[: len(future)] = np.linalg.norm(pred - future, axis=1)
            errors[name].append(err)
    return errors


def report(
    seed: int,
    scenes: int,
    val_scenes: int,
    perception_noise: tuple[tuple[float, float], ...] = (),
) -> dict[str, float]:
    """Mean L2 at 1/2/3 s and their average per oracle over the last ``val_scenes`` scenes
    (the datamodule's ``tail`` split: scene names sort by index)."""
    collected: dict[str, list[np.ndarray]] = {}
    for index in range(scenes - val_scenes, scenes):
        errors = scene_errors(seed, index, perception_noise=perception_noise)
        for name, errs in errors.items():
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
    parser.add_argument(
        "--scenes", type=int, default=SYNTHETIC_SCENES, help="scenes in the dataroot"
    )
    parser.add_argument("--val-scenes", type=int, default=8)
    parser.add_argument(
        "--perception-noise",
        default="",
        help="gap_sd:speed_sd pairs (m, m/s), comma-separated, e.g. 0.4:1.0,0.85:1.9",
    )
    args = parser.parse_args(argv)
    if not 0 < args.val_scenes <= args.scenes:
        parser.error(f"--val-scenes must be 1 to --scenes ({args.scenes}), got {args.val_scenes}")
    try:
        noise = tuple(
            (float(g), float(v))
            for g, v in (pair.split(":") for pair in args.perception_noise.split(",") if pair)
        )
    except ValueError:
        parser.error(
            f"--perception-noise must be gap_sd:speed_sd pairs, got {args.perception_noise!r}"
        )
    if any(g < 0 or v < 0 for g, v in noise):
        parser.error(f"--perception-noise must be >= 0, got {args.perception_noise!r}")
    result = report(args.seed, args.scenes, args.val_scenes, noise)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
