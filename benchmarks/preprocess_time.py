"""Time to preprocess one scene into the datamodule's cache (targets, map rasters, images).

The first run of any config caches every scene of its dataroot once (``build_cache``); this
times :func:`~datamodules.samples.preprocess_scene` on the first ``--scenes`` scenes and
prints the seconds per scene (median and range over ``--rounds`` rounds) and how much of it the
map rasters take::

    python benchmarks/preprocess_time.py [--dataroot DIR] [--version v1.0-trainval] [--scenes 3]

Without ``--dataroot`` it uses the default synthetic dataroot (generated into the cache if
absent).
"""

from __future__ import annotations

import argparse
import statistics
import time

from datamodules import map_raster
from datamodules.datamodule import NuScenesDataModule
from datamodules.nuscenes_reader import NuScenesTables
from datamodules.samples import preprocess_scene


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataroot", default=None)
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--scenes", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.rounds < 1:
        parser.error("--scenes and --rounds must be >= 1")
    dm = NuScenesDataModule(dataroot=args.dataroot, version=args.version)
    dm._ensure_dataroot()
    tables = NuScenesTables(dm.dataroot, args.version)
    scenes = range(min(args.scenes, len(tables.scenes)))
    layers = {}
    for i in scenes:
        location = tables.location(i)
        if location not in layers:
            layers[location] = map_raster.load_map_expansion(tables.map_file(location))
    totals, maps = [], []
    original = map_raster.map_targets
    spent = [0.0]

    def timed_map_targets(*a, **k):
        start = time.perf_counter()
        try:
            return original(*a, **k)
        finally:
            spent[0] += time.perf_counter() - start

    map_raster.map_targets = timed_map_targets  # preprocess_scene calls it through the module
    try:
        for _ in range(args.rounds):
            spent[0] = 0.0
            start = time.perf_counter()
            for i in scenes:
                location = tables.location(i)
                preprocess_scene(tables, i, layers[location], dm.image_size, dm.grid)
            totals.append((time.perf_counter() - start) / len(scenes))
            maps.append(spent[0] / len(scenes))
    finally:
        map_raster.map_targets = original
    result = {
        "seconds_per_scene": statistics.median(totals),
        "seconds_per_scene_min": min(totals),
        "seconds_per_scene_max": max(totals),
        "map_rasters_per_scene": statistics.median(maps),
    }
    print(
        f"{len(scenes)} scenes x {args.rounds} rounds: {result['seconds_per_scene']:.2f} s per "
        f"scene (range {min(totals):.2f}-{max(totals):.2f}), of which map rasters "
        f"{result['map_rasters_per_scene']:.2f} s"
    )
    return result


if __name__ == "__main__":
    main()
