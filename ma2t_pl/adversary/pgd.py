"""PGD: the one projected-ascent loop of every gradient attack, and the training adversary on it.

:func:`projected_ascent` is the loop the training adversary and the evaluation's white-box
attacks (:mod:`ma2t_pl.evaluation.white_box`) share. Each of its ``steps`` iterations is one
call of the caller's forward with the current noise, which returns the objective as groups of
(scalar, points); then one ``torch.autograd.grad`` per group onto that group's noise tensors
(never ``.backward()``: parameter ``.grad``, optimizer state and the DDP reducer stay
untouched), and per point: optional MI-FGSM momentum on the l1-normalised gradient, the norm's
step, the projection onto the point's ball after every step, and, for points with a value range
(image pixels), clipping so that ``clean + delta`` stays in range. Projection never needs the
clean tensor; only the range clipping does, and it uses the clean tensor of the latest forward
(a point downstream of other noise sees a clean tensor that moves with the upstream noise).

:func:`pgd_attack` is the inner maximisation of MA2T on that loop. Model-agnostic: the model is
any :class:`EndToEndModel` whose forward routes its interface tensors through the active
:class:`NoiseInjector`; the objective is :mod:`ma2t_pl.adversary.objectives`'. The training step
uses the final noise, as the paper does. ``keep_best`` instead returns the evaluated noise with
the highest objective; the module losses are batch means, so "best" is per batch, not per
sample.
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
from ma2t_pl.adversary.objectives import Group, objective_groups
from ma2t_pl.injection import EndToEndModel, InjectionPoint, NoiseInit, NoiseInjector, zeros_init

ValueRange = tuple[float, float] | None
StepCallback = Callable[[int, Mapping[str, Tensor], Mapping[str, Tensor]], None]
"""Called after each step with (step index, noise after projection and clipping, clean tensors)."""
Start = Callable[[str, Tensor, Tensor], Tensor]
"""(point, clean tensor, the random start) -> the start of the ascent at that point."""


@dataclass
class Forward:
    """What one forward at the current noise gives the ascent.

    ``groups``: the objective as (scalar, points whose noise ascends it); ``noise``: the leaf
    noise tensors the forward used, per point (a point's noise may be created by the forward);
    ``clean``: the clean tensor at every point, for the value-range clipping.
    """

    groups: list[Group]
    noise: Mapping[str, Tensor]
    clean: Mapping[str, Tensor]


def projected_ascent(
    forward: Callable[[dict[str, Tensor]], Forward],
    noise: Mapping[str, Tensor],
    norms: Mapping[str, Norm],
    steps: int,
    *,
    value_ranges: Mapping[str, ValueRange] | None = None,
    momentum: float = 0.0,
    on_step: StepCallback | None = None,
) -> dict[str, Tensor]:
    """``steps`` projected steepest-ascent steps from ``noise``; returns the final noise.

    ``norms`` names the points that ascend; ``noise`` may lack some of them when ``forward``
    creates their start (the training adversary's noise takes its shape from the first
    forward). ``momentum`` > 0 gives MI-FGSM steps; ``value_ranges`` the range of
    ``clean + delta`` per point (missing or None: unbounded).
    """
    ranges = dict(value_ranges or {})
    noise = {name: delta.detach().requires_grad_(True) for name, delta in noise.items()}
    velocity: dict[str, Tensor] = {}
    for step in range(steps):
        seen = forward(noise)
        grads = _noise_grads(seen.groups, seen.noise)
        with torch.no_grad():
            noise = {}
            for name, norm in norms.items():
                grad = grads[name]
                if momentum > 0:
                    grad = _momentum(velocity, name, grad, momentum)
                delta = ascent_step(
                    norm, seen.noise[name], grad, seen.clean[name], ranges.get(name)
                )
                noise[name] = delta.detach().requires_grad_(True)
        if on_step is not None:
            on_step(step, noise, seen.clean)
    return noise


def ascent_step(
    norm: Norm, delta: Tensor, grad: Tensor, clean: Tensor, value_range: ValueRange
) -> Tensor:
    """One step of every schedule: the norm's step up ``grad``, the projection onto its ball,
    then ``clean + delta`` clipped to ``value_range``."""
    return clip_to_range(norm.project(delta + norm.step(grad)), clean, value_range)


def clip_to_range(delta: Tensor, clean: Tensor, value_range: ValueRange) -> Tensor:
    """Keep ``clean + delta`` in ``value_range``; never grows any norm of ``delta``."""
    if value_range is None:
        return delta
    lo, hi = value_range
    return (clean + delta).clamp(lo, hi) - clean


def _noise_grads(groups: list[Group], noise: Mapping[str, Tensor]) -> dict[str, Tensor]:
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
    """MI-FGSM (Dong et al. 2018): ``g <- mu g + grad / ||grad||_1`` per sample."""
    l1 = per_sample_norm(grad, 1).clamp(min=1e-12).reshape((-1,) + (1,) * (grad.dim() - 1))
    velocity[name] = mu * velocity.get(name, torch.zeros_like(grad)) + grad / l1
    return velocity[name]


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
    start: Start | None = None,
) -> AttackResult:
    """Maximise the configured objective over the noise of ``config.points``.

    ``loss_weights`` are the DWAA module weights of the ``"total"`` objective (None: all ones).
    ``config.inner_steps`` steps (``steps``, or one for ``fgsm_rs``). ``start`` replaces the
    random (or zero) start: it gets the point's name, the clean tensor and the random start,
    and returns the start, which is projected onto the ball and clipped to the value range
    (the warm-start schedule's stored noise).
    """
    if config.schedule == "free":
        raise ValueError(
            "AdversaryConfig.schedule='free' has no inner loop: its noise is updated by the "
            "training step's own backward (ma2t_pl.adversary.free), not by pgd_attack"
        )
    config.validate_for(model)
    norms = config.norms()
    points = list(config.points)
    specs = {name: model.point(name) for name in points}
    init = _random_init(norms, specs) if config.random_start else zeros_init
    if start is not None:
        init = _given_start(start, init, norms, specs)
    objectives: list[Tensor] = []
    losses_seen: list[dict[str, Tensor]] = []
    best: tuple[float, dict[str, Tensor]] | None = None

    def score(noise: dict[str, Tensor]) -> tuple[NoiseInjector, list[Group]]:
        injector = NoiseInjector(set(points), noise=noise, init=init)
        losses = model(batch, noise=injector).losses
        check_reached(points, injector)
        groups = objective_groups(model, config, losses, loss_weights, points)
        objectives.append(sum(value.detach() for value, _ in groups))
        losses_seen.append({k: v.detach() for k, v in losses.items()})
        return injector, groups

    def forward(noise: dict[str, Tensor]) -> Forward:
        nonlocal best
        injector, groups = score(noise)
        if config.keep_best:
            best = _better(best, objectives[-1], injector.noise)
        return Forward(groups, injector.noise, injector.clean)

    with attack_mode(model, config.bn_mode):
        noise = projected_ascent(
            forward,
            {},
            norms,
            config.inner_steps,
            value_ranges={name: spec.value_range for name, spec in specs.items()},
            momentum=config.momentum,
            on_step=on_step,
        )
        if config.keep_best:
            with torch.no_grad():
                score(noise)
            best = _better(best, objectives[-1], noise)
            noise = best[1]

    return AttackResult(
        noise={name: delta.detach() for name, delta in noise.items()},
        objective_history=torch.stack(objectives).tolist(),
        loss_history=[{k: float(v) for k, v in seen.items()} for seen in losses_seen],
    )


def _random_init(norms: Mapping[str, Norm], specs: Mapping[str, InjectionPoint]) -> NoiseInit:
    """A random start inside each point's ball (see :mod:`norms`), clipped to its value range."""

    def init(name: str, x: Tensor) -> Tensor:
        return clip_to_range(norms[name].random_init(x), x, specs[name].value_range)

    return init


def _given_start(
    start: Start,
    fallback: NoiseInit,
    norms: Mapping[str, Norm],
    specs: Mapping[str, InjectionPoint],
) -> NoiseInit:
    """The caller's start, kept inside each point's ball and value range."""

    def init(name: str, x: Tensor) -> Tensor:
        delta = norms[name].project(start(name, x, fallback(name, x)).to(x.dtype))
        return clip_to_range(delta, x, specs[name].value_range)

    return init


def check_reached(points: list[str], injector: NoiseInjector) -> None:
    missing = [name for name in points if name not in injector.noise]
    if missing:
        raise RuntimeError(
            f"injection point(s) {', '.join(missing)} have a budget, but the model's forward never "
            "passed through them: the model must call inject(name, x) there, or the points must "
            "be declared with declare_injection_points"
        )


def _better(
    best: tuple[float, dict[str, Tensor]] | None, objective: Tensor, noise: Mapping[str, Tensor]
) -> tuple[float, dict[str, Tensor]]:
    value = float(objective)
    if best is None or value > best[0]:
        return value, {name: delta.detach().clone() for name, delta in noise.items()}
    return best
