"""Perturbing a batch as one attack column says, and the seed of the attack on a batch.

Determinism: an attack's seed for a batch mixes the run seed with the scene and frame index of
the batch's first sample (:func:`batch_seed`), so it does not depend on how many batches came
before; with a fixed batch size and seed a run repeats exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from torch import Tensor

from ma2t_pl.evaluation.adaptive import adaptive_attack
from ma2t_pl.evaluation.attacks import ATTACKS
from ma2t_pl.evaluation.conditions import CameraShuffle, grey_images
from ma2t_pl.evaluation.corruptions import CorruptImages
from ma2t_pl.evaluation.sanity import reference_pgd
from ma2t_pl.evaluation.specs import AttackSettings, AttackSpec, image_attack_kwargs
from ma2t_pl.evaluation.transfer import PerturbationStore
from ma2t_pl.injection import EndToEndModel, NoiseInjector
from ma2t_pl.randomness import SCENE_FACTOR, mix_seed


def batch_seed(seed: int, batch: Mapping[str, Any], batch_idx: int) -> int:
    """The attack seed of a batch, fixed by its first sample (see the module docstring)."""
    if "scene_index" in batch and "frame_index" in batch:
        scene, frame = int(batch["scene_index"][0]), int(batch["frame_index"][0])
        return mix_seed(seed, scene, frame, outer_factor=SCENE_FACTOR, bits=31)
    return mix_seed(seed, 0, batch_idx, outer_factor=SCENE_FACTOR, bits=31)


@dataclass
class Perturbed:
    """The inputs the model is evaluated on, and the attack's own damage values ``[B]``."""

    batch: dict[str, Any]
    noise: NoiseInjector | None = None
    damage: Tensor | None = None
    clean_damage: Tensor | None = None
    forwards: int = 0


def perturb(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    spec: AttackSpec,
    settings: AttackSettings,
    seed: int,
    shuffle: CameraShuffle | None = None,
) -> Perturbed:
    """Apply ``spec`` to ``batch`` (image and adaptive attacks need autograd).

    ``camera_shuffle`` needs ``shuffle``, its mapping over the evaluated dataset.
    """
    batch = dict(batch)
    if spec.kind == "clean":
        return Perturbed(batch)
    if spec.kind == "input":
        if spec.name == "grey":
            return Perturbed(grey_images(batch))
        if shuffle is None:
            raise ValueError(
                "camera_shuffle needs its mapping over the evaluated val samples (a CameraShuffle)"
            )
        return Perturbed(shuffle(batch))
    if spec.kind == "corruption":
        return Perturbed(CorruptImages(spec.name, spec.severity, seed)(batch))
    if spec.kind == "transfer":
        if spec.store is None:
            raise ValueError(f"transfer attack {spec.label!r} has no perturbation folder")
        return Perturbed(PerturbationStore(spec.store).apply(batch))
    if spec.kind == "adaptive":
        options = {"steps": settings.steps, "restarts": settings.restarts}
        kwargs = {k: v for k, v in options.items() if v is not None}
        out = adaptive_attack(
            model, batch, spec.name, seed=seed, step_rule=settings.protocol, **kwargs
        )
        injector = NoiseInjector(set(out.noise), noise=out.noise, requires_grad=False)
        return Perturbed(batch, injector, out.damage, out.clean_damage)
    if spec.kind == "reference":
        out = reference_pgd(model, batch, objective=settings.objective, seed=seed)
    else:
        out = ATTACKS[spec.name](model, batch, **image_attack_kwargs(spec.name, settings, seed))
    return Perturbed(
        {**batch, "img": out.adv_img}, None, out.damage, out.clean_damage, out.forwards
    )
