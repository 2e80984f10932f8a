"""The inner maximisation of MA2T: PGD on the noise of every configured injection point.

Model-agnostic: the model is any :class:`EndToEndModel` whose forward routes its interface tensors
through the active :class:`NoiseInjector`. Each of the ``steps`` iterations is one forward with
the current noise, the objective (:mod:`ma2t_pl.adversary.objectives`), one
``torch.autograd.grad`` per objective group onto that group's noise tensors (never
``.backward()``: parameter ``.grad``, optimizer state and the DDP reducer stay untouched), then
per point: optional MI-FGSM momentum on the l1-normalised gradient, the norm's step, the
projection onto the point's ball after every step, and, for points with a ``value_range``
(image pixels), clipping so that ``clean + delta`` stays in range. Projection never needs the
clean tensor; only the range clipping does, and it uses the clean tensor of the latest forward
(a point downstream of other noise sees a clean tensor that moves with the upstream noise).

The training step uses the final noise, as the paper does. ``keep_best`` instead returns the
evaluated noise with the highest objective; the module losses are batch means, so "best" is per
batch, not per sample.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ma2t_pl.adversary.attack_mode import attack_mode
from ma2t_pl.adversary.config import AdversaryConfig
from ma2t_pl.adversary.norms import Norm, per_sample_norm
from ma2t_pl.adversary.objectives import objective_groups
from ma2t_pl.injection import EndToEndModel, InjectionPoint, NoiseInit, NoiseInjector, zeros_init

StepCallback = Callable[[int, Mapping[str, Tensor], Mapping[str, Tensor]], None]
"""Called after each step with (step index, noise after projection and clipping, clean tensors)."""


@dataclass
class AttackResult:
    """The noise to train (or evaluate) on and the objective seen along the way.

    ``objective_history[k]`` and ``loss_history[k]`` (unweighted module losses) belong to the noise
    before step ``k``; with ``keep_best`` one more entry scores the final noise.
    """

    noise: dict[str, Tensor]
    objective_history: list[float]
    loss_history: list[dict[str, float]]


def pgd_attack(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    config: AdversaryConfig,
    loss_weights: Mapping[str, float] | None = None,
    on_step: StepCallback | None = None,
) -> AttackResult:
    """Maximise the configured objective over the noise of ``config.points``.

    ``loss_weights`` are the DWAA module weights of the ``"total"`` objective (None: all ones).
    """
    config.validate_for(model)
    norms = config.norms()
    points = list(config.points)
    specs = {name: model.point(name) for name in points}
    init = _random_init(norms, specs) if config.random_start else zeros_init
    noise: dict[str, Tensor] = {}
    velocity: dict[str, Tensor] = {}
    objectives: list[Tensor] = []
    losses_seen: list[dict[str, Tensor]] = []
    best: tuple[float, dict[str, Tensor]] | None = None

    with attack_mode(model, config.bn_mode):
        for step in range(config.steps):
            injector = NoiseInjector(set(points), noise=noise, init=init)
            losses = model(batch, noise=injector).losses
            _check_reached(points, injector)
            groups = objective_groups(model, config, losses, loss_weights, points)
            objective = sum(value.detach() for value, _ in groups)
            objectives.append(objective)
            losses_seen.append({k: v.detach() for k, v in losses.items()})
            if config.keep_best:
                best = _better(best, objective, injector.noise)
            grads = _noise_grads(groups, injector.noise)
            with torch.no_grad():
                noise = {}
                for name in points:
                    grad = grads[name]
                    if config.momentum > 0:
                        grad = _momentum(velocity, name, grad, config.momentum)
                    delta = norms[name].project(injector.noise[name] + norms[name].step(grad))
                    delta = _clip_to_range(specs[name], delta, injector.clean[name])
                    noise[name] = delta.detach().requires_grad_(True)
            if on_step is not None:
                on_step(step, noise, injector.clean)

        if config.keep_best:
            with torch.no_grad():
                injector = NoiseInjector(set(points), noise=noise)
                losses = model(batch, noise=injector).losses
                groups = objective_groups(model, config, losses, loss_weights, points)
                objective = sum(value.detach() for value, _ in groups)
            objectives.append(objective)
            losses_seen.append({k: v.detach() for k, v in losses.items()})
            best = _better(best, objective, noise)
            noise = best[1]

    return AttackResult(
        noise={name: delta.detach() for name, delta in noise.items()},
        objective_history=torch.stack(objectives).tolist(),
        loss_history=[{k: float(v) for k, v in seen.items()} for seen in losses_seen],
    )


def _random_init(norms: Mapping[str, Norm], specs: Mapping[str, InjectionPoint]) -> NoiseInit:
    """A random start inside each point's ball (see :mod:`norms`), clipped to its value range."""

    def init(name: str, x: Tensor) -> Tensor:
        return _clip_to_range(specs[name], norms[name].random_init(x), x)

    return init


def _clip_to_range(point: InjectionPoint, delta: Tensor, clean: Tensor) -> Tensor:
    """Keep ``clean + delta`` in the point's value range; never grows any norm of ``delta``."""
    if point.value_range is None:
        return delta
    lo, hi = point.value_range
    return (clean + delta).clamp(lo, hi) - clean


def _check_reached(points: list[str], injector: NoiseInjector) -> None:
    missing = [name for name in points if name not in injector.noise]
    if missing:
        raise RuntimeError(
            f"injection point(s) {', '.join(missing)} have a budget, but the model's forward never "
            "passed through them: the model must call inject(name, x) there, or the points must "
            "be declared with declare_injection_points"
        )


def _noise_grads(
    groups: list[tuple[Tensor, list[str]]], noise: Mapping[str, Tensor]
) -> dict[str, Tensor]:
    """One autograd.grad per group onto its own points; no path to the objective = zero grad."""
    grads: dict[str, Tensor] = {}
    for index, (objective, names) in enumerate(groups):
        inputs = [noise[name] for name in names]
        if objective.requires_grad:
            found = torch.autograd.grad(
                objective, inputs, retain_graph=index < len(groups) - 1, allow_unused=True
            )
        else:
            found = (None,) * len(inputs)
        for name, x, grad in zip(names, inputs, found, strict=True):
            grads[name] = torch.zeros_like(x) if grad is None else grad
    return grads


def _momentum(velocity: dict[str, Tensor], name: str, grad: Tensor, mu: float) -> Tensor:
    """MI-FGSM: ``g <- mu g + grad / ||grad||_1`` per sample."""
    l1 = per_sample_norm(grad, 1).clamp(min=1e-12).reshape((-1,) + (1,) * (grad.dim() - 1))
    velocity[name] = mu * velocity.get(name, torch.zeros_like(grad)) + grad / l1
    return velocity[name]


def _better(
    best: tuple[float, dict[str, Tensor]] | None, objective: Tensor, noise: Mapping[str, Tensor]
) -> tuple[float, dict[str, Tensor]]:
    value = float(objective)
    if best is None or value > best[0]:
        return value, {name: delta.detach().clone() for name, delta in noise.items()}
    return best
