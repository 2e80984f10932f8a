"""Check that ``evaluate`` gives the same numbers in one process and under 2-process CPU DDP.

A tiny, seeded, randomly initialised UniAD-mini is saved as a checkpoint and evaluated by
the evaluation's :func:`~ma2t_pl.evaluation.runner.evaluate` on the val scenes of ``--dataroot`` under clean, FGSM,
PGD-Linf and the module-wise adaptive attack, first with ``devices=1``, then with
``accelerator=cpu, devices=2, strategy=ddp`` (gloo). Every number of every attack (task metrics,
damage, sample and forward counts, per-sample planning L2) must be equal in both runs: the
metric states are float64 sums or gathered rows, so the reduction over ranks leaves nothing to a
tolerance. Rank 0 also checks that both ranks returned the same results, and that two DDP
misuses fail alike on every rank with a clear error instead of hanging or silently changing the
numbers: a ``limit_batches`` (counted per rank under DDP) and a rank without val batches (one
val scene for two processes).

Run it as a script (Lightning's ``ddp`` relaunches ``sys.argv``, so every rank runs the same
sequence of evaluations; rank 1 starts at the first DDP one)::

    python tests/harness/evaluate_ddp_check.py --dataroot DATAROOT --workdir DIR

The dataroot needs more than ``--val-scenes`` scenes (at least two val scenes, so each rank gets
one), all of one length, a multiple of ``--batch-size`` (so one process batches the samples as
the ranks do; see the runner's docstring). Torch runs one thread per process, so both runs
compute alike and two ranks do not overload two cores. Only rank 0 writes files:
``DIR/report.json`` with both results and the comparison. Exit status 0 means the numbers
matched and both misuses failed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from lightning.pytorch.utilities import rank_zero_only

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from datamodules.datamodule import NuScenesDataModule  # noqa: E402
from ma2t_pl.checkpoints import MODEL_CLASS_KEY, class_path, load_model  # noqa: E402
from ma2t_pl.evaluation.runner import evaluate, evaluate_model  # noqa: E402
from ma2t_pl.evaluation.specs import AttackSettings, parse_attacks  # noqa: E402
from ma2t_pl.evaluation.trainer import EvaluationRun  # noqa: E402
from ma2t_pl.models.uniad_mini import UniADMini  # noqa: E402

TINY_MODEL: dict[str, Any] = {
    "dim": 8,
    "bev_size": [8, 8],
    "num_queries": 8,
    "num_map_queries": 4,
    "modes": 2,
}
MODEL_CLASS = "ma2t_pl.models.uniad_mini.UniADMini"
IMAGE_SIZE = (64, 36)
SPECS = parse_attacks("clean,fgsm,pgd_linf", "module_wise")
UNTIMED = ("seconds",)  # wall time is the one entry that may differ between the runs


def save_checkpoint(path: Path, seed: int) -> Path:
    """A seeded random UniAD-mini in the checkpoint layout of ``DrivingModule``."""
    torch.manual_seed(seed)
    model = UniADMini(**TINY_MODEL)
    state = {f"model.{k}": v for k, v in model.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({MODEL_CLASS_KEY: class_path(model), "state_dict": state}, path)
    return path


def datamodule(args: argparse.Namespace, val_scenes: int) -> NuScenesDataModule:
    return NuScenesDataModule(
        dataroot=str(args.dataroot),
        version="v1.0-mini",
        image_size=IMAGE_SIZE,
        batch_size=args.batch_size,
        num_workers=0,
        cache_dir=str(args.workdir / "cache"),
        val_scenes=val_scenes,
    )


def run_evaluate(args: argparse.Namespace, ckpt: Path, run: EvaluationRun) -> dict[str, Any]:
    settings = AttackSettings(steps=args.steps, restarts=1, seed=args.seed)
    return evaluate(
        {"tiny": ckpt},
        datamodule(args, args.val_scenes),
        SPECS,
        settings,
        run,
        class_path=MODEL_CLASS,
        init_args=TINY_MODEL,
    )


def differences(a: Any, b: Any, where: str = "") -> list[str]:
    """Every place where two results documents differ, wall times left out."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return [f"{where}: keys {sorted(set(a) ^ set(b))} in one run only"]
        return [d for k in a if k not in UNTIMED for d in differences(a[k], b[k], f"{where}/{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: {len(a)} against {len(b)} entries"]
        pairs = enumerate(zip(a, b, strict=True))
        return [d for i, (x, y) in pairs for d in differences(x, y, f"{where}[{i}]")]
    return [] if a == b else [f"{where}: {a!r} against {b!r}"]


def ddp_error(
    args: argparse.Namespace, ckpt: Path, val_scenes: int, limit: int | float
) -> str | None:
    """The error of a DDP ``evaluate_model`` that must refuse to run; ``None`` if it ran."""
    run = EvaluationRun(limit_batches=limit, **ddp_options())
    try:
        evaluate_model(
            load_model(ckpt, MODEL_CLASS, TINY_MODEL),
            datamodule(args, val_scenes),
            SPECS[:1],
            run=run,
        )
    except ValueError as err:
        return str(err)
    return None


def ddp_options() -> dict[str, Any]:
    return {
        "accelerator": "cpu",
        "devices": 2,
        "progress": False,
        "trainer_kwargs": {"strategy": "ddp"},
    }


def main(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    workdir = args.workdir.resolve()
    args.workdir = workdir
    ckpt = workdir / "tiny.ckpt"
    rank = rank_zero_only.rank
    if rank == 0:  # before the first DDP run, so rank 1 (started there) finds everything
        save_checkpoint(ckpt, args.seed)
        single = run_evaluate(args, ckpt, EvaluationRun(accelerator="cpu", progress=False))
    ddp = run_evaluate(args, ckpt, EvaluationRun(**ddp_options()))
    if not dist.is_initialized() or dist.get_world_size() != 2:
        raise RuntimeError("evaluate_ddp_check: expected a 2-process process group")
    gathered: list[Any] = [None, None]
    dist.all_gather_object(gathered, ddp)
    errors = {
        "limit_batches": ddp_error(args, ckpt, args.val_scenes, limit=1),
        "empty_rank": ddp_error(args, ckpt, val_scenes=1, limit=1.0),
    }
    if rank != 0:
        return 0
    mismatches = differences(single, ddp)
    report = {
        "world_size": dist.get_world_size(),
        "single": single,
        "ddp": ddp,
        "mismatches": mismatches,
        "ranks_equal": not differences(gathered[0], gathered[1]),
        "errors": errors,
    }
    (workdir / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    failed = mismatches or not report["ranks_equal"] or None in errors.values()
    if failed:
        print(f"evaluate_ddp_check FAILED: {mismatches[:10]}, errors {errors}", file=sys.stderr)
    return 1 if failed else 0


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataroot", type=Path, required=True, help="a v1.0-mini dataroot")
    parser.add_argument("--workdir", type=Path, required=True, help="folder for outputs")
    parser.add_argument("--steps", type=int, default=2, help="attack steps (PGD, module-wise)")
    parser.add_argument("--val-scenes", type=int, default=2, help="val scenes (the last ones)")
    parser.add_argument("--batch-size", type=int, default=2, help="samples per batch and rank")
    parser.add_argument("--seed", type=int, default=0, help="model and attack seed")
    return parser.parse_args(argv)


def leave_process_group() -> None:
    """Tear the gloo group down before the interpreter exits.

    Left to interpreter shutdown, gloo's worker threads are sometimes still alive when their
    ``std::thread`` objects are destroyed, which aborts the process ("terminate called without
    an active exception", exit -6) after all its work is done.
    """
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


if __name__ == "__main__":
    try:
        code = main(parse(sys.argv[1:]))
    finally:
        leave_process_group()
    sys.exit(code)
