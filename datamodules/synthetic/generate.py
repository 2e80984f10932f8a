"""Build a synthetic nuScenes dataroot: world -> render -> write, scenes in parallel.

Each scene is generated and rendered from its own ``default_rng([seed, index])`` streams, so the
result does not depend on the number of workers or the order in which they finish.
"""

from __future__ import annotations

from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from datamodules.spec import DEFAULT_IMAGE_SIZE, SAMPLES_PER_SCENE
from datamodules.synthetic.nuscenes_writer import write_dataroot
from datamodules.synthetic.recording import generate_scene
from datamodules.synthetic.render import render_scene
from datamodules.synthetic.scene_types import SceneLog
from datamodules.synthetic.world import render_rng


def rendered_scene(
    seed: int, index: int, image_size: tuple[int, int], samples_per_scene: int = SAMPLES_PER_SCENE
) -> SceneLog:
    """One scene with its six camera images per keyframe."""
    scene = generate_scene(seed, index, samples_per_scene)
    render_scene(scene, image_size, render_rng(seed, index))
    return scene


def _build(args: tuple[int, int, tuple[int, int], int]) -> SceneLog:
    return rendered_scene(*args)


def generate_dataroot(
    out: Path,
    scenes: int,
    seed: int,
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
    version: str = "v1.0-trainval",
    workers: int = 2,
    samples_per_scene: int = SAMPLES_PER_SCENE,
) -> Path:
    """Generate ``scenes`` scenes with ``seed`` into the dataroot ``out``; returns ``out``."""
    if scenes < 1:
        raise ValueError(f"scenes must be >= 1, got {scenes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    jobs = [(seed, i, tuple(image_size), samples_per_scene) for i in range(scenes)]
    progress = dict(total=scenes, desc="generating scenes", unit="scene")
    if workers == 1:
        logs = [_build(job) for job in tqdm(jobs, **progress)]
    else:
        with get_context("spawn").Pool(workers) as pool:
            logs = list(tqdm(pool.imap(_build, jobs), **progress))
    write_dataroot(out, version, logs, image_size=tuple(image_size))
    return out
