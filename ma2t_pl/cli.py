"""The ``ma2t`` command: Lightning's fit/validate/test/predict plus the project's own tools.

``ma2t fit|validate|test|predict`` is a :class:`LightningCLI` over :class:`DrivingModule` and
:class:`NuScenesDataModule`, driven by the YAML files in ``configs/``. ``ma2t data ...`` generates,
previews and verifies nuScenes dataroots. ``main(args)`` runs a command and returns what it made
(for Python callers and tests; errors are raised); ``console_main`` is the console script and
``python -m ma2t_pl``: it turns the errors of user input into one line (:func:`user_error`).
"""

from __future__ import annotations

import argparse
import dis
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from datamodules.spec import SYNTHETIC_SCENES, SYNTHETIC_VAL_SCENES

if TYPE_CHECKING:
    from lightning.pytorch.cli import LightningCLI

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")

# ``ma2t --help``: one line per command main() dispatches (a test keeps the two lists equal).
SUBCOMMANDS = {
    "fit": "train a model, vanilla or adversarial, from a YAML of configs/ (LightningCLI)",
    "validate": "one pass over the validation split: the clean metrics of a checkpoint",
    "test": "the same over the test loader (the val scenes; nuScenes test has no labels)",
    "predict": "the model's predictions on the val scenes",
    "data": "generate, preview, verify or count the scenarios of a nuScenes-format dataroot",
    "baselines": "trivial baselines on the validation split: the numbers a model must beat",
    "evaluate": "clean and attacked evaluation of checkpoints: results.json, table.md/csv",
    "report": "tables and PNG figures from results.json files and training logs",
    "experiment": "train, evaluate and tabulate one of the paper's experiments (resumable)",
    "closed-loop": "drive routes of the synthetic world, scored as Bench2Drive (table.md, GIF)",
    "attack": "learn a universal camera perturbation on a surrogate checkpoint (attack uap)",
}
# Each command's module is imported when the command runs: Lightning and torch take seconds to
# import, which ``ma2t --help`` and the light tools need not wait for.
DEBUG_ENV = "MA2T_DEBUG"
# Exception types the project raises, with a message for the user, when it checks its input.
USER_ERROR_TYPES = (
    ValueError,  # DatasetFormatError is one
    TypeError,
    KeyError,
    FileNotFoundError,
    FileExistsError,
    IsADirectoryError,
    NotADirectoryError,
    PermissionError,
)
_PROJECT_DIRS = tuple(
    str(Path(__file__).resolve().parents[1] / name) + os.sep
    for name in ("ma2t_pl", "datamodules", "callbacks")
)


def lightning_main(args: list[str]) -> LightningCLI:
    from ma2t_pl.lightning_cli import lightning_main as run

    return run(args)


def data_main(args: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="ma2t data", description=__doc__)
    sub = parser.add_subparsers(dest="action", required=True)
    gen = sub.add_parser("generate", help="write a synthetic nuScenes-format dataroot")
    gen.add_argument("--out", type=Path, required=True, help="dataroot folder to create")
    gen.add_argument("--scenes", type=int, default=SYNTHETIC_SCENES, help="number of 10 s scenes")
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
    sce = sub.add_parser(
        "scenarios",
        help="shares of a synthetic dataroot's keyframes by what decides them (ability, cause), "
        "and how many of its standing keyframes end in a start",
    )
    sce.add_argument("--dataroot", type=Path, required=True)
    sce.add_argument("--version", default="v1.0-trainval")
    sce.add_argument("--out", type=Path, default=None, help="also write the counts as JSON")
    ns = parser.parse_args(args)

    if ns.action == "generate":
        from datamodules.synthetic.generate import generate_dataroot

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
    elif ns.action == "scenarios":
        from datamodules.synthetic.scenario_stats import scenario_stats, stats_table

        stats = scenario_stats(ns.dataroot, ns.version)
        print(stats_table(stats))
        if ns.out is not None:
            ns.out.write_text(json.dumps(stats, indent=1))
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


def baselines_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ma2t baselines",
        description="Trivial baselines on the validation split: the numbers a model must beat.",
    )
    parser.add_argument("--dataroot", default=None, help="nuScenes dataroot (default: synthetic)")
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument(
        "--val-scenes",
        type=int,
        default=SYNTHETIC_VAL_SCENES,
        help=f"the last N scenes are the val split (default {SYNTHETIC_VAL_SCENES}: the data's, the "
        "one the models train and are judged on)",
    )
    parser.add_argument(
        "--val-stride",
        type=int,
        default=1,
        help="judge on every k-th sample of each val scene (data.val_stride; default 1: all)",
    )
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
    return parser


def baselines_main(args: list[str]) -> dict[str, float]:
    parser = baselines_parser()
    ns = parser.parse_args(args)

    from datamodules.datamodule import NuScenesDataModule
    from ma2t_pl.baselines import BLIND_MAX_STEPS, baseline_report

    max_steps = BLIND_MAX_STEPS if ns.blind_max_steps is None else ns.blind_max_steps
    if max_steps < 100:
        parser.error(f"--blind-max-steps must be >= 100 (one held-out evaluation), got {max_steps}")

    dm = NuScenesDataModule(
        dataroot=ns.dataroot,
        version=ns.version,
        val_scenes=ns.val_scenes,
        val_stride=ns.val_stride,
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


def closed_loop_main(args: list[str]) -> dict[str, Any]:
    from ma2t_pl.closed_loop.cli import closed_loop_main as run

    return run(args)


def attack_main(args: list[str]) -> Any:
    from ma2t_pl.evaluation.attack_cli import attack_main as run

    return run(args)


COMMANDS = {
    "data": data_main,
    "baselines": baselines_main,
    "evaluate": evaluate_main,
    "report": report_main,
    "experiment": experiment_main,
    "closed-loop": closed_loop_main,
    "attack": attack_main,
}


USAGE = "usage: ma2t COMMAND [ARGS] (ma2t COMMAND --help: the options of a command)"


def top_level_help() -> str:
    """``ma2t --help``: every command, one line each."""
    width = max(len(name) for name in SUBCOMMANDS) + 2
    lines = [
        USAGE,
        "",
        "Adversarial training and robustness evaluation of end-to-end driving models.",
        "",
        "commands:",
        *(f"  {name:<{width}}{line}" for name, line in SUBCOMMANDS.items()),
        "",
        "options:",
        f"  {'--help':<{width}}this list",
        f"  {'--debug':<{width}}anywhere in a command (or {DEBUG_ENV}=1): show the traceback of",
        f"  {'':<{width}}an input error (bad config, option, file, dataroot), else one line",
    ]
    return "\n".join(lines)


def main(args: list[str] | None = None) -> Any:
    args = list(sys.argv[1:] if args is None else args)
    if args[:1] in (["-h"], ["--help"]):
        print(top_level_help())
        raise SystemExit(0)
    if not args:
        print(f"{USAGE}\nma2t: error: give a command; ma2t --help lists them", file=sys.stderr)
        raise SystemExit(2)
    if args[0] in COMMANDS:
        return COMMANDS[args[0]](args[1:])
    if args[0] in LIGHTNING_COMMANDS or args[0].startswith("-"):
        return lightning_main(args)
    known = ", ".join([*LIGHTNING_COMMANDS, *COMMANDS])
    raise SystemExit(f"ma2t: unknown command {args[0]!r}; choose one of: {known}")


def _raised_by_project(err: BaseException) -> bool:
    """Whether ``err`` comes from a ``raise`` statement in this project's own code.

    Where the traceback ends tells a check of the input (``raise ValueError("...")`` in
    ma2t_pl/, datamodules/ or callbacks/) from a bug: an error raised inside a library, or
    raised by Python itself in our code (a bad index, a wrong call), ends elsewhere or on
    another instruction.
    """
    tb = err.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    code = tb.tb_frame.f_code
    if not str(Path(code.co_filename).resolve()).startswith(_PROJECT_DIRS):
        return False
    return any(
        ins.offset == tb.tb_lasti and ins.opname == "RAISE_VARARGS"
        for ins in dis.get_instructions(code)
    )


def user_error(err: BaseException) -> BaseException | None:
    """The error of user input in ``err``, or None for a bug (which keeps its traceback).

    The rule: an exception of :data:`USER_ERROR_TYPES` (or a checkpoint that cannot be written,
    :class:`ma2t_pl.checkpoint_io.CheckpointWriteError`) raised on purpose by the project's code
    (:func:`_raised_by_project`). Lightning re-raises errors of the model's and datamodule's
    hooks as they are, but jsonargparse wraps those of the classes it instantiates (``raise ...
    from err``), so the ``__cause__`` chain is searched and its first such error returned.
    """
    # a checkpoint that cannot be written (disk full) is the user's to fix too; its module loads
    # Lightning, so it is looked up only where it was imported (else none was raised)
    io = sys.modules.get("ma2t_pl.checkpoint_io")
    error_types = (*USER_ERROR_TYPES, io.CheckpointWriteError) if io else USER_ERROR_TYPES
    seen: set[int] = set()
    current: BaseException | None = err
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        if isinstance(current, error_types) and _raised_by_project(current):
            return current
        current = current.__cause__
    return None


def _message(err: BaseException) -> str:
    if isinstance(err, KeyError) and len(err.args) == 1 and isinstance(err.args[0], str):
        return err.args[0]  # str(KeyError) would quote it
    return str(err)


def console_main(args: list[str] | None = None) -> int:
    """The ``ma2t`` console script: runs :func:`main`, returns the exit status for the shell.

    A user error (:func:`user_error`) prints its message on one line and returns 2, as an
    argument error of argparse does; ``--debug`` (taken out of the arguments) or
    ``MA2T_DEBUG=1`` lets it raise with its traceback instead. Other errors always raise.
    """
    args = list(sys.argv[1:] if args is None else args)
    debug = "--debug" in args or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    args = [a for a in args if a != "--debug"]
    try:
        main(args)
    except Exception as err:
        found = None if debug else user_error(err)
        if found is None:
            raise
        print(f"ma2t: error: {_message(found)}", file=sys.stderr)
        print(f"(ma2t --debug ... or {DEBUG_ENV}=1 shows the traceback)", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(console_main())
