"""Whole evaluations: every checkpoint under every attack, black-box transfer, sanity checks.

:func:`evaluate_model` validates one model under a list of attack columns
(:mod:`~ma2t_pl.evaluation.specs`) in the evaluation's Trainer
(:mod:`~ma2t_pl.evaluation.trainer`) with :class:`~ma2t_pl.evaluation.lightning_module.
AttackedEvaluation`; :func:`evaluate` does that for every checkpoint and adds the transfer
attacks, the sanity checks and the sample figure: the results document of ``ma2t evaluate``.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.utilities import rank_zero_only
from torch import Tensor

from ma2t_pl.checkpoints import MODEL_CLASS_KEY, import_class, load_checkpoint, load_model
from ma2t_pl.checkpoints import class_path as class_path_of  # evaluate() has a class_path option
from ma2t_pl.evaluation.attacks import ATTACKS
from ma2t_pl.evaluation.lightning_module import AttackedEvaluation
from ma2t_pl.evaluation.naming import unique_names  # noqa: F401 (ma2t_pl.closed_loop imports it from here)
from ma2t_pl.evaluation.objectives import slice_batch
from ma2t_pl.evaluation.perturb import batch_seed, perturb
from ma2t_pl.evaluation.sample_figure import SamplePanel, draw_sample
from ma2t_pl.evaluation.sanity import (
    REFERENCE_LABEL,
    batch_checks,
    reference_check,
    transfer_checks,
)
from ma2t_pl.evaluation.specs import AttackSettings, AttackSpec
from ma2t_pl.evaluation.trainer import EvaluationRun
from ma2t_pl.evaluation.transfer import strongest
from ma2t_pl.injection import EndToEndModel


def evaluate_model(
    model: EndToEndModel,
    datamodule: Any,
    specs: Sequence[AttackSpec],
    settings: AttackSettings = AttackSettings(),  # noqa: B008 (frozen dataclass)
    run: EvaluationRun | None = None,
    store_root: Path | None = None,
) -> dict[str, dict[str, Any]]:
    """Results per attack label: ``metrics`` (every task metric), damage, seconds, samples."""
    run = run or EvaluationRun()
    trainer = run.trainer()
    run.check_world_size(trainer.world_size)
    module = AttackedEvaluation(model, specs, settings, store_root)
    trainer.validate(module, datamodule=datamodule, verbose=False)
    return module.results


def evaluate(
    checkpoints: Mapping[str, Path],
    datamodule: Any,
    specs: Sequence[AttackSpec],
    settings: AttackSettings = AttackSettings(),  # noqa: B008 (frozen dataclass)
    run: EvaluationRun | None = None,
    *,
    class_path: str | None = None,
    init_args: Mapping[str, Any] | None = None,
    transfer_from: Mapping[str, Path] | None = None,
    sanity: bool = False,
    work_dir: Path | None = None,
    figure: Path | None = None,
) -> dict[str, Any]:
    """Every checkpoint under every attack, optional black-box transfer and sanity checks.

    Returns the results document (``settings``, ``models``, ``sources``, ``sanity``) that
    ``ma2t evaluate`` writes as ``results.json``; under DDP every rank returns the same numbers.
    Transfer sources are built from the class their checkpoint records (the config's
    ``init_args`` apply when it is the configured class); their image attacks' perturbations are
    stored under ``work_dir/transfer/<source>/<attack>``. ``figure`` names a PNG of the first val
    sample (:func:`sample_figure`), drawn by rank 0 only.
    """
    run = run or EvaluationRun()
    results: dict[str, Any] = {
        "settings": {
            "attacks": [s.label for s in specs],
            "steps": settings.steps,
            "restarts": settings.restarts,
            "square_queries": settings.square_queries,
            "objective": settings.objective,
            "seed": settings.seed,
            "limit_batches": run.limit_batches,
            **settings.describe(),
        },
        "models": {},
        "sources": {},
        "sanity": None,
    }
    evaluated = list(specs)
    if sanity and not any(s.kind == "reference" for s in evaluated):
        evaluated.append(AttackSpec(REFERENCE_LABEL, "reference", REFERENCE_LABEL))
    models: dict[str, EndToEndModel] = {}
    for name, ckpt in checkpoints.items():
        model = load_model(ckpt, class_path, init_args)
        models[name] = model
        results["models"][name] = {
            "checkpoint": str(ckpt),
            "model_class": class_path_of(model),
            "attacks": evaluate_model(model, datamodule, evaluated, settings, run),
            "transfer": {},
        }
    if transfer_from:
        _transfer(results, models, datamodule, specs, settings, run, transfer_from, work_dir,
                  class_path, init_args)  # fmt: skip
    if sanity:
        results["sanity"] = [c.as_dict() for c in _sanity(results, models, datamodule, settings)]
        for check in results["sanity"]:
            if not check["passed"]:
                warnings.warn(
                    f"SANITY CHECK FAILED: {check['name']}: {check['detail']}",
                    RuntimeWarning,
                    stacklevel=2,
                )
    if figure is not None:
        results["figure"] = str(figure)
        if rank_zero_only.rank == 0:  # one writer under DDP, and rank 0 holds the first sample
            sample_figure(figure, models, datamodule, specs, settings)
    return results


def _transfer(
    results: dict[str, Any],
    models: Mapping[str, EndToEndModel],
    datamodule: Any,
    specs: Sequence[AttackSpec],
    settings: AttackSettings,
    run: EvaluationRun,
    sources: Mapping[str, Path],
    work_dir: Path | None,
    class_path: str | None,
    init_args: Mapping[str, Any] | None,
) -> None:
    image_specs = [s for s in specs if s.kind == "image"]
    if not image_specs:
        raise ValueError("--transfer-from needs at least one image attack in --attacks")
    if work_dir is None:
        raise ValueError("transfer attacks need a work_dir to store their perturbations in")
    configured = import_class(class_path) if class_path else None
    for source, ckpt in sources.items():
        recorded = load_checkpoint(Path(ckpt)).get(MODEL_CLASS_KEY)
        same = configured is not None and recorded and import_class(recorded) is configured
        model = load_model(ckpt, recorded, init_args if same else None)
        root = Path(work_dir) / "transfer" / source
        own, transferred = transfer_attacks(
            model, models, datamodule, image_specs, settings, run, root
        )
        results["sources"][source] = {
            "checkpoint": str(ckpt),
            "model_class": class_path_of(model),
            "attacks": own,
        }
        for target, entry in transferred.items():
            results["models"][target]["transfer"][source] = entry


def transfer_attacks(
    source: EndToEndModel,
    targets: Mapping[str, EndToEndModel],
    datamodule: Any,
    image_specs: Sequence[AttackSpec],
    settings: AttackSettings,
    run: EvaluationRun,
    root: Path,
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """Black box: the image attacks run on ``source`` and stored under ``root``, then applied to
    every target. Returns the source's own results and, per target, ``{"attacks",
    "strongest"}`` (the transferred attack that did the most damage)."""
    own = evaluate_model(source, datamodule, image_specs, settings, run, root)
    stored = [AttackSpec(s.label, "transfer", s.label, store=root / s.label) for s in image_specs]
    transferred = {}
    for name, model in targets.items():
        attacks = evaluate_model(model, datamodule, stored, settings, run)
        transferred[name] = {"attacks": attacks, "strongest": strongest(attacks)}
    return own, transferred


def _sanity(
    results: Mapping[str, Any],
    models: Mapping[str, EndToEndModel],
    datamodule: Any,
    settings: AttackSettings,
) -> list[Any]:
    """The batch checks on the first model and val batch, and the transfer checks."""
    checks = []
    if models:
        model = next(iter(models.values()))
        checks += batch_checks(
            model,
            first_batch(datamodule, model),
            pgd=functools.partial(ATTACKS["pgd_linf"], step_rule=settings.protocol),
            steps=settings.pgd_steps,
            restarts=settings.restarts or 1,
            objective=settings.objective,
            seed=settings.seed,
        )
    checks += reference_check(results["models"])
    checks += transfer_checks(results["models"])
    return checks


def first_batch(datamodule: Any, model: EndToEndModel) -> dict[str, Any]:
    """The first val batch on the model's device."""
    device = next(model.parameters()).device
    batch = next(iter(datamodule.val_dataloader()))
    return {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}


def sample_figure(
    path: Path,
    models: Mapping[str, EndToEndModel],
    datamodule: Any,
    specs: Sequence[AttackSpec],
    settings: AttackSettings = AttackSettings(),  # noqa: B008 (frozen dataclass)
) -> Path:
    """The first val sample: the first model clean and attacked, every other model attacked
    ("defended"), under the first attack of ``specs`` that is not ``clean`` or an input condition."""
    attack = next((s for s in specs if s.kind not in ("clean", "input", "transfer")), None)
    if attack is None:
        raise ValueError("the sample figure needs an attack besides 'clean'")
    names = list(models)
    full = first_batch(datamodule, models[names[0]])
    batch = slice_batch(full, 0, int(full["img"].shape[0]))
    panels = []
    for k, name in enumerate(names):
        model = models[name]
        for spec in [AttackSpec("clean", "clean"), attack] if k == 0 else [attack]:
            perturbed = perturb(model, batch, spec, settings, batch_seed(settings.seed, batch, 0))
            with torch.no_grad():
                out = model(perturbed.batch, noise=perturbed.noise)
            role = "clean" if spec.kind == "clean" else ("attacked" if k == 0 else "defended")
            title = f"{name} {role}" + ("" if spec.kind == "clean" else f" ({spec.label})")
            panels.append(SamplePanel(title, perturbed.batch["img"][0], out.outputs))
    return draw_sample(Path(path), batch, panels)
