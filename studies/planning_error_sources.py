"""Where the blind planner's error lies, and what perfect perception of the present removes.

Each validation keyframe is tagged by what its next 3 s bring that the keyframe itself does not
show, from the same simulation that made the scene (first match wins):

* ``start``: the ego stands (< 0.3 m/s) and drives off (> 1 m/s) within 3 s;
* ``light_change``: the light at the ego's next stop line changes colour within 3 s;
* ``lead_event``: a road user the ego's driver reacts to within 3 s begins a random brake
  event (``Actor.events``) within 3 s;
* ``walker_start``: such a road user, a pedestrian, starts walking within 3 s;
* ``gate_open``: a manoeuvre's gate (a gap in traffic) opens within 3 s;
* ``new_cause``: something new binds the ego within 3 s (a lead caught up with, a line whose
  braking point comes, a curve);
* ``standing``: the ego stands and stays;
* ``steady``: none of these: what binds the ego now binds it for 3 s.

Two planners of the blind protocol (``ma2t_pl.baselines``; training length picked on held-out
training scenes, one seed) are fitted on the training scenes: ``blind`` (ego status and
command) and ``blocker`` (plus the obstacle and the stop line the world's driver reacts to,
``planning_data_scaling.py``'s perfect perception of the present). Per tag: its share of the
keyframes with a full 3 s future, each planner's planning L2 avg (1/2/3 s) there, its share of
each planner's summed error, and each planner's mean absolute error across (lidar x) and along
(lidar y) the ego's heading::

    python studies/planning_error_sources.py [--out DIR] [--val-scenes 40] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))

from planning_data_scaling import BLOCKER_FEATURES, annotation_samples  # noqa: E402

from datamodules.spec import KEYFRAME_HZ, SAMPLES_PER_SCENE, SYNTHETIC_SCENES  # noqa: E402
from datamodules.synthetic.traffic_control import TRAFFIC_LIGHT  # noqa: E402
from datamodules.synthetic.world import SIM_HZ, build_scene  # noqa: E402
from ma2t_pl.baselines import fit_blind_planner, select_blind_steps  # noqa: E402
from ma2t_pl.metrics.planning import plan_l2_errors  # noqa: E402

TAGS = (
    "start", "light_change", "lead_event", "walker_start", "gate_open", "new_cause", "standing",
    "steady",
)  # fmt: skip
STANDING = 0.3  # m/s, as the standing statistics of ``ma2t data scenarios``
HORIZON_S = 3.0
REPORTED = [1, 3, 5]  # waypoints at 1, 2 and 3 s


def horizon_tags(seed: int, index: int, samples: int = SAMPLES_PER_SCENE) -> list[str]:
    """One tag of ``TAGS`` per keyframe of scene ``index`` (module docstring)."""
    per = round(SIM_HZ / KEYFRAME_HZ)
    horizon = round(HORIZON_S * SIM_HZ)
    sim = build_scene(seed, index, samples).simulation
    steps = samples * per + horizon
    speed, cause, blocker, light, started, gates = [], [], [], [], [], []
    for _ in range(steps):
        st = sim.state()
        blocker.append(int(sim.obstacles(st)[2][0]))
        line, _ = sim.ego_line()
        control = sim.controls[line] if line >= 0 else None
        lit = control is not None and control.kind == TRAFFIC_LIGHT
        light.append((line, control.state(sim.time) if lit else ""))  # type: ignore[union-attr]
        speed.append(float(sim.v[0]))
        started.append(sim.started.copy())
        gates.append(tuple(g.open for g in sim.gates))
        sim.step(1.0 / SIM_HZ, st.xy[0])
        cause.append(sim.ego_cause)
    onsets = [(i, t0) for i, a in enumerate(sim.actors) for t0, _, _ in a.events]
    tags = []
    for k in range(samples):
        t, end = k * per, min(k * per + horizon, steps - 1)
        ahead = range(t + 1, end + 1)
        binding = set(blocker[t : end + 1])
        if speed[t] < STANDING and max(speed[j] for j in ahead) > 1.0:
            tag = "start"
        elif light[t][1] and any(
            light[j][0] == light[t][0] != -1 and light[j][1] != light[t][1] for j in ahead
        ):
            tag = "light_change"
        elif any(i in binding and t < t0 * SIM_HZ <= end for i, t0 in onsets):
            tag = "lead_event"
        elif any(
            i in binding and not started[t][i] and started[end][i] for i in range(len(sim.actors))
        ):
            tag = "walker_start"
        elif gates[t] != gates[end]:
            tag = "gate_open"
        elif any(cause[j] and cause[j] != cause[t] for j in ahead):
            tag = "new_cause"
        else:
            tag = "standing" if speed[t] < STANDING else "steady"
        tags.append(tag)
    return tags


def planner_errors(
    train: dict[str, Tensor], val: dict[str, Tensor], features: Tensor, val_features: Tensor
) -> tuple[np.ndarray, np.ndarray]:
    """Per val sample: the fitted planner's L2 avg over 1/2/3 s and its mean absolute error
    per axis ``[N, 2]``, for the planner on ``features`` in place of the ego status."""
    fit = {**train, "ego_status": features}
    steps = select_blind_steps(fit, seed=0)
    model, _ = fit_blind_planner(fit, steps, seed=0)
    plan = model.plan({**val, "ego_status": val_features})
    target = val["ego_fut_traj"]
    l2 = plan_l2_errors(plan, target)[:, REPORTED].mean(1)
    axes = (plan - target).abs()[:, REPORTED].mean(1)
    return l2.numpy(), axes.numpy()


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=None, help="keep (or reuse) the dataroot and cache here")
    parser.add_argument("--val-scenes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0, help="the synthetic data's seed")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    train, val = annotation_samples(
        args.out, SYNTHETIC_SCENES, args.val_scenes, args.seed, args.workers
    )
    scenes = val["scene_index"].unique().tolist()
    with ProcessPoolExecutor(args.workers) as pool:
        tagged = pool.map(horizon_tags, [args.seed] * len(scenes), scenes)
        per_scene = dict(zip(scenes, tagged, strict=True))
    keyframes = zip(val["scene_index"].tolist(), val["frame_index"].tolist(), strict=True)
    tags = np.array([per_scene[s][f] for s, f in keyframes])
    full = (val["ego_fut_mask"][:, REPORTED] > 0).all(1).numpy()

    def blocker(d: dict[str, Tensor]) -> Tensor:
        return torch.cat([d["ego_status"], d["sim"][:, :BLOCKER_FEATURES]], dim=1)

    blind, blind_axes = planner_errors(train, val, train["ego_status"], val["ego_status"])
    known, known_axes = planner_errors(train, val, blocker(train), blocker(val))
    report: dict[str, dict[str, float]] = {}
    print(f"{full.sum()} val keyframes with a full 3 s future: blind {blind[full].mean():.3f} m, "
          f"blocker {known[full].mean():.3f} m")  # fmt: skip
    print("| next 3 s | share | blind L2 | blocker L2 | share of blind error | of blocker error "
          "| blind across / along | blocker across / along |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for tag in TAGS:
        rows = full & (tags == tag)
        if not rows.any():
            continue
        row = {
            "share": float(rows.sum() / full.sum()),
            "blind": float(blind[rows].mean()),
            "blocker": float(known[rows].mean()),
            "blind_error_share": float(blind[rows].sum() / blind[full].sum()),
            "blocker_error_share": float(known[rows].sum() / known[full].sum()),
        }
        report[tag] = row
        b, k = blind_axes[rows].mean(0), known_axes[rows].mean(0)
        print(
            f"| {tag} | {row['share']:.1%} | {row['blind']:.3f} | {row['blocker']:.3f} "
            f"| {row['blind_error_share']:.1%} | {row['blocker_error_share']:.1%} "
            f"| {b[0]:.3f} / {b[1]:.3f} | {k[0]:.3f} / {k[1]:.3f} |"
        )
    return report


if __name__ == "__main__":
    main()
