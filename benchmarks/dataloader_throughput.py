"""Samples per second of the warm-cache train loader, for a few worker counts.

``python benchmarks/dataloader_throughput.py [--dataroot DIR --version V] [--batch-size 4]
[--workers 0 2] [--batches 50]``; without ``--dataroot`` it uses the embedded synthetic dataroot
(generated and cached on first use, which is not timed).
"""

from __future__ import annotations

import argparse
import time

from datamodules.datamodule import NuScenesDataModule
from datamodules.spec import SYNTHETIC_VAL_SCENES


def throughput(dm: NuScenesDataModule, batches: int) -> float:
    """Samples/s over ``batches`` batches, after one warm-up batch (worker start-up excluded)."""
    loader = dm.train_dataloader()
    it = iter(loader)
    next(it)
    seen, start = 0, time.perf_counter()
    for _ in range(batches):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        seen += len(batch["sample_token"])
    return seen / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataroot", default=None)
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--batches", type=int, default=50)
    parser.add_argument("--val-scenes", type=int, default=SYNTHETIC_VAL_SCENES)
    args = parser.parse_args(argv)
    for workers in args.workers:
        dm = NuScenesDataModule(
            args.dataroot,
            args.version,
            batch_size=args.batch_size,
            num_workers=workers,
            val_scenes=args.val_scenes,
        )
        dm.prepare_data()
        dm.setup("fit")
        rate = throughput(dm, args.batches)
        print(f"batch {args.batch_size}, {workers} workers: {rate:.0f} samples/s")


if __name__ == "__main__":
    main()
