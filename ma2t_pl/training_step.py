"""The loss of one training step, clean or adversarial: what ``DrivingModule.training_step`` and
the step-time benchmark both run.

With an adversary: the inner maximisation over the noise at the model's injection points
(:func:`ma2t_pl.adversary.pgd_attack`, gradients with respect to the noise only), then the
outer loss ``sum_j W_j L_j`` on the forward with the final noise, optionally mixed with the
clean loss, ``(1 - c) L_adv + c L_clean``. Without one, the clean loss.

The ``warm_start`` schedule starts the inner loop from each sample's stored noise and stores
the final noise (:class:`~ma2t_pl.adversary.warm_start.WarmStartStore`). The ``free``
schedule has no inner loop: its one forward carries the noise of
:class:`~ma2t_pl.adversary.free.FreeNoise` (leaves needing grad), and the caller steps that noise
with :meth:`FreeNoise.ascend` after the backward of ``total``.
"""

from __future__ import annotations

from collections.abc import Mapping
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

from torch import Tensor

from ma2t_pl.adversary import AdversaryConfig, attack_mode, pgd_attack
from ma2t_pl.adversary.free import FreeNoise
from ma2t_pl.adversary.objectives import weighted_total
from ma2t_pl.adversary.pgd import check_reached
from ma2t_pl.adversary.warm_start import Exchange, WarmStartStore, sample_ids
from ma2t_pl.injection import EndToEndModel, NoiseInjector
from ma2t_pl.randomness import seeded


@dataclass
class StepLosses:
    """The outer objective, the module losses of its forward and, when mixed in, the clean ones."""

    total: Tensor
    losses: dict[str, Tensor]
    clean_losses: dict[str, Tensor] | None = None


def step_losses(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    weights: Mapping[str, float],
    adversary: AdversaryConfig | None = None,
    clean_loss_weight: float = 0.0,
    seed: int | None = None,
    store: WarmStartStore | None = None,
    exchange: Exchange | None = None,
    free: FreeNoise | None = None,
) -> StepLosses:
    """The losses of one step with module weights ``weights``; ``seed`` fixes the attack's random
    start (None: the global generator's state). ``store`` holds the ``warm_start`` schedule's
    noise (required by it), ``exchange`` shares its updates between DDP ranks; ``free`` the
    ``free`` schedule's carried noise (required by it)."""
    if adversary is None:
        losses = model(batch).losses
        return StepLosses(weighted_total(losses, weights), losses)
    if adversary.schedule == "free":
        if free is None:
            raise ValueError(
                "AdversaryConfig.schedule='free' needs a FreeNoise (DrivingModule makes one)"
            )
        injector = free.injector()
        losses = model(batch, noise=injector).losses
        check_reached(list(adversary.points), injector)
        return _mixed(model, batch, weights, losses, clean_loss_weight)
    start, ids = None, []
    if adversary.schedule == "warm_start":
        if store is None:
            raise ValueError(
                "AdversaryConfig.schedule='warm_start' needs a WarmStartStore (DrivingModule "
                "makes one)"
            )
        ids = sample_ids(batch)
        start = store.start(ids)
    draw = nullcontext() if seed is None else seeded(seed, batch["img"].device)
    with draw, attack_mode(model, adversary.bn_mode):
        attack = pgd_attack(model, batch, adversary, weights, start=start)
    if start is not None:
        store.update(ids, attack.noise, exchange)
    noise = NoiseInjector(points=set(attack.noise), noise=attack.noise, requires_grad=False)
    losses = model(batch, noise=noise).losses
    return _mixed(model, batch, weights, losses, clean_loss_weight)


def _mixed(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    weights: Mapping[str, float],
    losses: dict[str, Tensor],
    clean_loss_weight: float,
) -> StepLosses:
    """The adversarial losses' weighted total, mixed with the clean one when asked."""
    total = weighted_total(losses, weights)
    clean_losses = None
    if clean_loss_weight > 0:
        clean_losses = model(batch).losses
        c = clean_loss_weight
        total = (1 - c) * total + c * weighted_total(clean_losses, weights)
    return StepLosses(total, losses, clean_losses)
