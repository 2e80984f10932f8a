"""How the learned planners' gain over the blind one grows with the number of training scenes.

``planning_headroom.py`` fits privileged planners on the default data (30 training scenes). This
asks whether the -20 % bar is a matter of data: it writes an annotation-only synthetic dataroot
(grey images, the scenes themselves are those of the same seed; no rendering, so hundreds of
scenes take minutes), reads its targets through the datamodule's own cache, and fits every
planner of the blind protocol (``ma2t_pl.baselines``: training length picked on held-out
training scenes, mean over seeds) on the first ``n`` training scenes for each ``n`` of
``--sizes``, judged on the same ``--val-scenes`` scenes throughout:

* ``blind``: ego status + command; ``lead`` / ``agents``: plus the true nearest lead / the
  8 nearest true agents (``planning_headroom.py``);
* ``route``: plus the curve speed limit of the ego's own route 0, 10, 20 and 30 m ahead (what a
  planner reading the map along its route could know);
* ``blocker``: plus the obstacle the ego's simulated driver itself reacts to at that instant
  (free gap, its speed along the ego's path, presence: the IDM inputs of ``agents.Simulation``)
  and the stop line that demands the ego stop (its gap, presence);
* ``blocker_route``: both.

``route`` and ``blocker`` come from re-running the world's simulation, not from the dataset,
so they exist for synthetic scenes only::

    python studies/planning_data_scaling.py [--sizes 30,120,480] [--val-scenes 40] [--seeds 2]
        [--planners blind,blocker] [--out DIR]   # default: a temporary folder, removed afterwards
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))

from planning_headroom import PRIVILEGED_INPUTS, fit_planners  # noqa: E402

from datamodules.datamodule import NuScenesDataModule  # noqa: E402
from datamodules.spec import KEYFRAME_HZ, SAMPLES_PER_SCENE  # noqa: E402
from datamodules.synthetic.nuscenes_writer import write_dataroot  # noqa: E402
from datamodules.synthetic.recording import generate_scene  # noqa: E402
from datamodules.synthetic.world import SIM_HZ, build_scene  # noqa: E402
from ma2t_pl.baselines import BLIND_MAX_STEPS, PLAN_KEYS  # noqa: E402

GREY_IMAGE_SIZE = (16, 9)  # the planners never look at the images
ROUTE_LOOKAHEAD = (0.0, 10.0, 20.0, 30.0)  # metres ahead on the ego's route
SPEED_CAP = 20.0  # m/s: the route's speed limit on a straight is unbounded
GAP_CAP = 80.0  # m: no obstacle in the ego's corridor
KEYS = PLAN_KEYS + ("gt_boxes", "agent_mask")
BLOCKER_FEATURES = 5  # obstacle gap, speed, presence; the stop line's gap, presence
SIM_FEATURES = BLOCKER_FEATURES + len(ROUTE_LOOKAHEAD)  # and the route's speed limits


def simulator_features(seed: int, index: int, samples: int = SAMPLES_PER_SCENE) -> np.ndarray:
    """``[samples, SIM_FEATURES]`` per keyframe of scene ``index``: the ego's IDM obstacle
    (gap / GAP_CAP, its speed, presence) and its route's speed limits ``ROUTE_LOOKAHEAD`` ahead
    (capped at ``SPEED_CAP``), from the same simulation that made the scene."""
    sim = build_scene(seed, index, samples).simulation
    per_keyframe = round(SIM_HZ / KEYFRAME_HZ)
    ahead = np.array(ROUTE_LOOKAHEAD)
    rows = []
    for step in range(samples * per_keyframe):
        state = sim.state()
        if step % per_keyframe == 0:
            gap, lead_speed, blocker = sim.obstacles(state)  # the ego is vehicle 0
            line = sim.ego_line_gap()
            _, _, limits = sim._lookup(sim.path_index[:1], sim.s[:1] + ahead)
            rows.append(
                [min(gap[0], GAP_CAP) / GAP_CAP, lead_speed[0], float(blocker[0] >= 0)]
                + [min(line, GAP_CAP) / GAP_CAP, float(np.isfinite(line))]
                + list(np.minimum(limits, SPEED_CAP))
            )
        sim.step(1.0 / SIM_HZ, state.xy[0])
    return np.array(rows, np.float32)


def _scene_log(job: tuple[int, int, int]):
    return generate_scene(*job)


def write_annotation_dataroot(
    out: Path,
    scenes: int,
    seed: int,
    workers: int = 2,
    samples: int = SAMPLES_PER_SCENE,
    version: str = "v1.0-trainval",
) -> Path:
    """Scenes ``0..scenes-1`` of ``seed`` as a nuScenes dataroot with grey images."""
    jobs = [(seed, i, samples) for i in range(scenes)]
    with ProcessPoolExecutor(workers) as pool:
        logs = list(pool.map(_scene_log, jobs, chunksize=4))
    write_dataroot(out, version, logs, image_size=GREY_IMAGE_SIZE)
    return out


def planning_samples(dm: NuScenesDataModule, train: bool) -> dict[str, Tensor]:
    """The planners' inputs and targets of a set-up datamodule's split, straight from its cache
    (no image is loaded), with each sample's ``scene_index`` and ``frame_index``."""
    dataset = dm.train_set if train else dm.val_set
    assert dataset is not None, "call setup() first"
    parts: dict[str, list[Tensor]] = {k: [] for k in (*KEYS, "scene_index", "frame_index")}
    for scene, arrays in zip(dataset.scenes, dataset.arrays, strict=True):
        for k in KEYS:
            parts[k].append(torch.from_numpy(np.array(arrays[k])))
        n = scene["samples"]
        parts["scene_index"].append(torch.full((n,), scene["index"], dtype=torch.int64))
        parts["frame_index"].append(torch.arange(n))
    data = {k: torch.cat(v) for k, v in parts.items()}
    data["agent_mask"] = data["agent_mask"].bool()
    return data


def add_simulator_features(
    data: dict[str, Tensor], seed: int, workers: int = 2, samples: int = SAMPLES_PER_SCENE
) -> None:
    """``data["sim"]``: :func:`simulator_features` of each sample's scene and keyframe."""
    scenes = data["scene_index"].unique().tolist()
    n = len(scenes)
    with ProcessPoolExecutor(workers) as pool:
        features = pool.map(simulator_features, [seed] * n, scenes, [samples] * n)
        per_scene = dict(zip(scenes, features, strict=True))
    keyframes = zip(data["scene_index"].tolist(), data["frame_index"].tolist(), strict=True)
    rows = [per_scene[scene][frame] for scene, frame in keyframes]
    data["sim"] = torch.from_numpy(np.stack(rows))


def annotation_samples(
    out: str | None, scenes: int, val_scenes: int, seed: int, workers: int = 2
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """The training and val samples (:func:`planning_samples` with :func:`add_simulator_features`)
    of scenes ``0..scenes-1`` of ``seed`` written without images under ``out`` (reused if
    there; a temporary folder, removed afterwards, without ``out``)."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(out or tmp)
        dataroot = root / "nuscenes"
        if not dataroot.exists():
            write_annotation_dataroot(dataroot, scenes, seed, workers)
        dm = NuScenesDataModule(
            dataroot=str(dataroot), image_size=GREY_IMAGE_SIZE, val_scenes=val_scenes,
            cache_dir=str(root / "cache"), num_workers=0,
        )  # fmt: skip
        dm.setup("fit")
        train, val = planning_samples(dm, train=True), planning_samples(dm, train=False)
    for data in (train, val):
        add_simulator_features(data, seed, workers)
    return train, val


PLANNER_INPUTS: dict[str, Callable[[Mapping[str, Tensor]], Tensor]] = {
    # no futures kept, and the stop-line inputs are the scenario labels' (headroom script)
    **{k: v for k, v in PRIVILEGED_INPUTS.items() if k in ("blind", "lead", "agents")},
    "route": lambda d: torch.cat([d["ego_status"], d["sim"][:, BLOCKER_FEATURES:]], dim=1),
    "blocker": lambda d: torch.cat([d["ego_status"], d["sim"][:, :BLOCKER_FEATURES]], dim=1),
    "blocker_route": lambda d: torch.cat([d["ego_status"], d["sim"]], dim=1),
}


def scaling_report(
    train: Mapping[str, Tensor],
    val: Mapping[str, Tensor],
    sizes: list[int],
    seeds: tuple[int, ...] = (0, 1),
    max_steps: int = BLIND_MAX_STEPS,
    on_size: Callable[[int, dict[str, float]], None] | None = None,
    planners: tuple[str, ...] = tuple(PLANNER_INPUTS),
) -> dict[int, dict[str, float]]:
    """Per training size ``n`` (the ``n`` lowest scene indices of ``train``), each of
    ``planners``' val planning L2 avg (mean over ``seeds``) and, as ``<name>_vs_blind``, its
    gain over blind (always fitted); ``on_size(n, row)`` is called as each size is done (the
    largest takes the longest)."""
    inputs = {k: PLANNER_INPUTS[k] for k in PLANNER_INPUTS if k == "blind" or k in planners}
    order = train["scene_index"].unique(sorted=True)
    report: dict[int, dict[str, float]] = {}
    for n in sizes:
        keep = torch.isin(train["scene_index"], order[:n])
        subset = {k: v[keep] for k, v in train.items()}
        row = fit_planners(subset, val, inputs, seeds, max_steps)
        for name in inputs:
            if name != "blind":
                row[f"{name}_vs_blind"] = row[name] / row["blind"] - 1
        report[n] = row
        if on_size is not None:
            on_size(n, row)
    return report


def main(argv: list[str] | None = None) -> dict[int, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="30,120,480", help="training scenes, comma-separated")
    parser.add_argument("--val-scenes", type=int, default=40)
    parser.add_argument("--seeds", type=int, default=2, help="blind-protocol seeds per planner")
    parser.add_argument("--seed", type=int, default=0, help="the synthetic data's seed")
    parser.add_argument("--max-steps", type=int, default=BLIND_MAX_STEPS)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None, help="keep the dataroot and its cache here")
    parser.add_argument(
        "--planners", default=",".join(PLANNER_INPUTS), help="comma-separated; blind always"
    )
    args = parser.parse_args(argv)
    planners = tuple(p for p in args.planners.split(",") if p)
    unknown = sorted(set(planners) - set(PLANNER_INPUTS))
    if unknown:
        parser.error(f"--planners: unknown {unknown}; known: {', '.join(PLANNER_INPUTS)}")
    try:
        sizes = sorted({int(s) for s in args.sizes.split(",")})
    except ValueError:
        parser.error(f"--sizes must be comma-separated integers, got {args.sizes!r}")
    if sizes[0] < 2 or args.val_scenes < 1 or args.seeds < 1:
        parser.error("--sizes must be >= 2 (one scene is held out), --val-scenes and --seeds >= 1")
    scenes = sizes[-1] + args.val_scenes
    train, val = annotation_samples(args.out, scenes, args.val_scenes, args.seed, args.workers)

    def show(n: int, row: dict[str, float]) -> None:
        print(f"{n} training scenes: {json.dumps(row)}", flush=True)

    seeds = tuple(range(args.seeds))
    report = scaling_report(train, val, sizes, seeds, args.max_steps, show, planners)
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
