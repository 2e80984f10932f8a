"""CPU time to generate one synthetic scene, by stage: world, ground texture, rendering, writing.

Tracks the synthetic dataset's generation budget: for the first ``--scenes`` scenes of
``--seed`` with ``--samples`` keyframes each it runs the steps of
:func:`~datamodules.synthetic.generate.rendered_scene` and
:func:`~datamodules.synthetic.nuscenes_writer.write_dataroot` one after the other in this
process and prints the CPU seconds per scene of each::

    OMP_NUM_THREADS=1 python benchmarks/render_time.py [--scenes 4] [--samples 20]

Rendering covers the renderer's set-up (lighting, camera rays) and the six images of every
keyframe; writing covers the JPEGs and tables of all scenes, into a temporary directory.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from datamodules.spec import DEFAULT_IMAGE_SIZE, SAMPLES_PER_SCENE
from datamodules.synthetic.ground import ground_texture
from datamodules.synthetic.nuscenes_writer import write_dataroot
from datamodules.synthetic.recording import generate_scene
from datamodules.synthetic.render import Renderer, random_lighting
from datamodules.synthetic.world import render_rng

STAGES = ("world", "texture", "render", "write")


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--samples", type=int, default=SAMPLES_PER_SCENE, help="keyframes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=DEFAULT_IMAGE_SIZE[0])
    parser.add_argument("--height", type=int, default=DEFAULT_IMAGE_SIZE[1])
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.samples < 1:
        parser.error("--scenes and --samples must be >= 1")
    size = (args.width, args.height)
    spent = dict.fromkeys(STAGES, 0.0)
    scenes = []
    for index in range(args.scenes):
        start = time.process_time()
        scene = generate_scene(args.seed, index, args.samples)
        spent["world"] += time.process_time() - start
        # the steps of render_scene, timed apart
        rng = render_rng(args.seed, index)
        start = time.process_time()
        texture = ground_texture(scene.map, rng)
        spent["texture"] += time.process_time() - start
        start = time.process_time()
        renderer = Renderer(size, texture, random_lighting(rng))
        for frame in scene.frames:
            frame.images = renderer.render(frame)
        spent["render"] += time.process_time() - start
        scenes.append(scene)
    with tempfile.TemporaryDirectory() as out:
        start = time.process_time()
        write_dataroot(Path(out), "v1.0-trainval", scenes, image_size=size)
        spent["write"] += time.process_time() - start
    result = {stage: seconds / args.scenes for stage, seconds in spent.items()}
    result["total"] = sum(result[stage] for stage in STAGES)
    print(
        f"{args.scenes} scenes x {args.samples} keyframes at {size[0]}x{size[1]}, CPU-s per "
        "scene: " + ", ".join(f"{k} {v:.2f}" for k, v in result.items())
    )
    return result


if __name__ == "__main__":
    main()
