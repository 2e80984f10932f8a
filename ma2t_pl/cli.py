"""The ``ma2t`` command: Lightning's fit/validate/test/predict plus the project's own tools.

``ma2t fit|validate|test|predict`` is a :class:`LightningCLI` over :class:`DrivingModule` and
:class:`NuScenesDataModule`, driven by the YAML files in ``configs/``. ``ma2t data ...`` generates
and previews synthetic nuScenes dataroots. ``main(args)`` is what the console script and
``python -m ma2t_pl`` call, and what tests call with an argument list.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from lightning.pytorch.cli import LightningCLI

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")


class MA2TCLI(LightningCLI):
    """LightningCLI whose checkpoints are always read with ``weights_only=True``."""

    def _prepare_subcommand_kwargs(self, subcommand: str) -> dict[str, Any]:
        kwargs = super()._prepare_subcommand_kwargs(subcommand)
        if "weights_only" in kwargs and kwargs["weights_only"] is None:
            kwargs["weights_only"] = True
        return kwargs


def lightning_main(args: list[str]) -> MA2TCLI:
    from datamodules.datamodule import NuScenesDataModule
    from ma2t_pl.lightning_module import DrivingModule

    return MA2TCLI(
        DrivingModule,
        NuScenesDataModule,
        args=args,
        save_config_kwargs={"overwrite": True},
        trainer_defaults={"inference_mode": False},
    )


def data_main(args: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="ma2t data", description=__doc__)
    sub = parser.add_subparsers(dest="action", required=True)
    gen = sub.add_parser("generate", help="write a synthetic nuScenes-format dataroot")
    gen.add_argument("--out", type=Path, required=True, help="dataroot folder to create")
    gen.add_argument("--scenes", type=int, default=38, help="number of 20 s scenes")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--image-size", type=int, nargs=2, default=(128, 72), metavar=("W", "H"))
    gen.add_argument("--version", default="v1.0-trainval")
    gen.add_argument("--workers", type=int, default=2)
    prev = sub.add_parser("preview", help="draw one sample's six images and BEV targets to a PNG")
    prev.add_argument("--dataroot", type=Path, required=True)
    prev.add_argument("--version", default="v1.0-trainval")
    prev.add_argument("--index", type=int, default=0, help="sample index in the dataset")
    prev.add_argument("--out", type=Path, required=True, help="PNG file to write")
    ver = sub.add_parser(
        "verify",
        help="check every file a dataroot's tables reference and list all problems (exit 1 if any)",
    )
    ver.add_argument("--dataroot", type=Path, required=True)
    ver.add_argument("--version", default="v1.0-trainval")
    ver.add_argument("--workers", type=int, default=1, help="processes decoding the images")
    ns = parser.parse_args(args)

    if ns.action == "generate":
        from datamodules.generate import generate_dataroot

        if ns.scenes <= 0:
            parser.error(f"--scenes must be positive, got {ns.scenes}")
        root = generate_dataroot(
            ns.out,
            scenes=ns.scenes,
            seed=ns.seed,
            image_size=tuple(ns.image_size),
            version=ns.version,
            workers=ns.workers,
        )
        print(f"wrote {ns.scenes} scenes to {root}")
    elif ns.action == "preview":
        from datamodules.preview import render_preview

        out = render_preview(ns.dataroot, ns.index, ns.out, version=ns.version)
        print(f"wrote {out}")
    else:
        from datamodules.verify import verify_dataroot

        if ns.workers < 1:
            parser.error(f"--workers must be >= 1, got {ns.workers}")
        report = verify_dataroot(ns.dataroot, ns.version, workers=ns.workers)
        for problem in report.problems:
            print(problem)
        print(report.summary())
        if not report.ok:
            raise SystemExit(1)


def baselines_main(args: list[str]) -> dict[str, float]:
    parser = argparse.ArgumentParser(
        prog="ma2t baselines",
        description="Trivial baselines on the validation split: the numbers a model must beat.",
    )
    parser.add_argument("--dataroot", default=None, help="nuScenes dataroot (default: synthetic)")
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--val-scenes", type=int, default=8)
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--out", type=Path, default=None, help="also write the numbers as JSON")
    parser.add_argument(
        "--blind-max-steps",
        type=int,
        default=None,
        help="most Adam steps of the blind planner (the held-out curve picks up to this many; "
        "default 3000)",
    )
    parser.add_argument(
        "--val-samples",
        type=int,
        default=None,
        help="judge on the first N validation samples only, in loader order (the samples of an "
        "evaluation limited to its first N / batch-size batches; default: the whole split)",
    )
    ns = parser.parse_args(args)

    import json

    from datamodules.datamodule import NuScenesDataModule
    from ma2t_pl.baselines import BLIND_MAX_STEPS, baseline_report

    max_steps = BLIND_MAX_STEPS if ns.blind_max_steps is None else ns.blind_max_steps
    if max_steps < 100:
        parser.error(f"--blind-max-steps must be >= 100 (one held-out evaluation), got {max_steps}")

    dm = NuScenesDataModule(
        dataroot=ns.dataroot,
        version=ns.version,
        val_scenes=ns.val_scenes,
        cache_dir=ns.cache_dir,
        num_workers=0,
        batch_size=32,
    )
    dm.prepare_data()
    dm.setup("fit")
    val_loader = dm.val_dataloader()
    n_val = len(val_loader.dataset)
    if ns.val_samples is not None and not 0 < ns.val_samples <= n_val:
        parser.error(
            f"--val-samples must be in 1..{n_val} (the validation split), got {ns.val_samples}"
        )
    report = baseline_report(dm.train_dataloader(), val_loader, max_steps, ns.val_samples)
    text = json.dumps(report, indent=2)
    print(text)
    if ns.out is not None:
        ns.out.write_text(text + "\n")
    return report


def evaluate_main(args: list[str]) -> dict[str, Any]:
    from ma2t_pl.evaluation.cli import evaluate_main as run

    return run(args)


def report_main(args: list[str]) -> list[Path]:
    from ma2t_pl.evaluation.cli import report_main as run

    return run(args)


def experiment_main(args: list[str]) -> dict[str, Any]:
    from ma2t_pl.experiments.cli import experiment_main as run

    return run(args)


COMMANDS = {
    "data": data_main,
    "baselines": baselines_main,
    "evaluate": evaluate_main,
    "report": report_main,
    "experiment": experiment_main,
}


def main(args: list[str] | None = None) -> Any:
    args = list(sys.argv[1:] if args is None else args)
    if args and args[0] in COMMANDS:
        return COMMANDS[args[0]](args[1:])
    if not args or args[0] in LIGHTNING_COMMANDS or args[0].startswith("-"):
        return lightning_main(args)
    known = ", ".join([*LIGHTNING_COMMANDS, *COMMANDS])
    raise SystemExit(f"ma2t: unknown command {args[0]!r}; choose one of: {known}")


def console_main() -> int:
    """The ``ma2t`` console script: ``main`` returns objects for Python callers, the shell gets 0."""
    main()
    return 0


if __name__ == "__main__":
    raise SystemExit(console_main())
