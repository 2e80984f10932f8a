"""``ma2t attack uap``: learn a universal camera perturbation on a surrogate checkpoint.

``ma2t attack uap --ckpt runs/vanilla_uniad_mini/checkpoints/last.ckpt --config
configs/vanilla_uniad_mini.yaml --norm linf --eps 8/255 --out uap_linf.pt`` learns the UAP on the
training split of the config's data (:mod:`ma2t_pl.evaluation.universal`), checks it on the
held-out (val) split against random noise of the same budget, and writes one file for
``ma2t closed-loop --attack uap:FILE``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ma2t_pl.cli_types import positive_int
from ma2t_pl.evaluation.threat import parse_eps
from ma2t_pl.evaluation.universal import (
    DEFAULT_UAP_STEPS,
    UAP_NORMS,
    UAP_OBJECTIVES,
    UAPSettings,
    UniversalPerturbation,
    file_sha256,
    learn_uap,
    mean_plan_l2,
    random_perturbation,
    save_uap,
)


def _eps(text: str) -> float:
    try:
        return parse_eps(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def attack_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ma2t attack", description="Make attacks that are stored and applied later."
    )
    sub = parser.add_subparsers(dest="action", required=True)
    p = sub.add_parser(
        "uap",
        help="learn a universal camera perturbation on a surrogate checkpoint",
        description="Sign-SGD over minibatches of training frames: one perturbation of every "
        "camera that maximises the surrogate's planning error (or collision loss).",
    )
    p.add_argument("--ckpt", type=Path, required=True, help="the surrogate checkpoint")
    p.add_argument("--config", type=Path, default=None, help="YAML with model.model and data")
    p.add_argument("--model", default=None, help="uniad_mini | vad_mini (instead of --config)")
    p.add_argument("--norm", default="linf", choices=UAP_NORMS)
    p.add_argument(
        "--eps",
        type=_eps,
        default=None,
        help="budget in [0, 1] pixels over all cameras, e.g. 8/255 (default: l-inf 8/255, l2 "
        "the evaluation's l2 budget for the image size)",
    )
    p.add_argument("--steps", type=positive_int, default=DEFAULT_UAP_STEPS, help="minibatch steps")
    p.add_argument("--batch-size", type=positive_int, default=8, help="frames per minibatch")
    p.add_argument("--step-size", type=_eps, default=None, help="step (default eps / 10)")
    p.add_argument("--objective", default="plan_l2", choices=UAP_OBJECTIVES)
    p.add_argument("--seed", type=int, default=0, help="order of the minibatches")
    p.add_argument("--out", type=Path, required=True, help="the UAP file to write (.pt)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--dataroot", default=None, help="data.dataroot (default: the config's)")
    p.add_argument("--version", default=None, help="data.version")
    p.add_argument("--cache-dir", default=None, help="data.cache_dir")
    p.add_argument("--val-scenes", type=positive_int, default=None, help="data.val_scenes")
    p.add_argument(
        "--val-stride", type=positive_int, default=None, help="every k-th held-out sample (1)"
    )
    return parser


def data_module(ns: argparse.Namespace) -> Any:
    """The config's data section with the command's overrides; no loader processes."""
    from datamodules.datamodule import NuScenesDataModule
    from ma2t_pl.evaluation.cli import read_config

    data = dict(read_config(ns.config).get("data") or {}) if ns.config else {}
    for option in ("dataroot", "version", "cache_dir", "val_scenes", "val_stride"):
        value = getattr(ns, option)
        if value is not None:
            data[option] = value
    data["batch_size"] = ns.batch_size
    data["num_workers"] = 0
    return NuScenesDataModule(**data)


def uap_main(ns: argparse.Namespace, parser: argparse.ArgumentParser) -> UniversalPerturbation:
    from datamodules.samples import collate_samples
    from ma2t_pl.checkpoints import load_model
    from ma2t_pl.evaluation.cli import model_section

    if not ns.ckpt.is_file():
        parser.error(f"--ckpt {ns.ckpt}: no such checkpoint file")
    try:
        class_path, init_args = model_section(ns.config, ns.model)
        settings = UAPSettings(
            ns.norm, ns.eps, ns.steps, ns.batch_size, ns.step_size, ns.objective, ns.seed
        )
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))
    model = load_model(ns.ckpt, class_path, init_args)
    dm = data_module(ns)
    dm.prepare_data()
    dm.setup("fit")
    train = dm.train_set
    delta, budget, history = learn_uap(
        model, train, collate_samples, settings, progress=not ns.no_progress
    )
    noise = random_perturbation(tuple(delta.shape), budget, ns.seed)
    clean, samples = mean_plan_l2(model, dm.val_dataloader(), None)
    held_out = {
        "split": "val",
        "samples": samples,
        "stride": dm.val_stride,
        "metric": "planning L2 (m), mean over samples of the L2 over the valid future steps",
        "clean": clean,
        "random": mean_plan_l2(model, dm.val_dataloader(), noise)[0],
        "uap": mean_plan_l2(model, dm.val_dataloader(), delta)[0],
    }
    uap = UniversalPerturbation(
        delta=delta,
        norm=budget.norm,
        eps=budget.eps,
        settings={
            "steps": settings.steps,
            "batch_size": settings.batch_size,
            "step_size": settings.step(budget.eps),
            "objective": settings.objective,
            "seed": settings.seed,
            "objective_by_step": history,  # each minibatch's, before its step
        },
        surrogate={
            "checkpoint": str(ns.ckpt.resolve()),
            "sha256": file_sha256(ns.ckpt),
            "class_path": f"{type(model).__module__}.{type(model).__qualname__}",
        },
        data={
            "dataroot": str(dm.dataroot),
            "version": dm.version,
            "image_size": list(dm.image_size),
            "split": "train",
            "scenes": len(train.scenes),
            "samples": len(train),
        },
        held_out=held_out,
    )
    save_uap(uap, ns.out)
    print(
        f"UAP {budget.norm} eps {budget.eps:.6g} (achieved {uap.achieved:.6g}) after "
        f"{settings.steps} steps on {len(train)} training frames, objective {settings.objective}"
    )
    print(
        f"held-out planning L2 ({samples} val samples): clean {clean:.4f} m, random noise of "
        f"the same budget {held_out['random']:.4f} m, UAP {held_out['uap']:.4f} m"
    )
    print(f"wrote {ns.out}")
    return uap


def attack_main(args: list[str]) -> UniversalPerturbation:
    parser = attack_parser()
    ns = parser.parse_args(args)
    return uap_main(ns, parser)
