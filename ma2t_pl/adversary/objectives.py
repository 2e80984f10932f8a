"""What the noise ascends: the objective of the inner maximisation as groups of (scalar, points).

Each group is one scalar and the injection points whose noise follows its gradient; the PGD loop
takes one ``torch.autograd.grad`` per group. ``"total"``: one group, the weighted sum
``sum_j W_j L_j`` over all points (the paper, with the current DWAA weights). ``"sub_loss"``: one
group per distinct ``feeds`` loss, holding the points that feed it. ``"plan"``: one group, the
planning loss, over all points.

The losses are batch means, so the gradient with respect to one sample's noise is that sample's
own gradient divided by the batch size; sign and normalised steps do not see that factor.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torch import Tensor

from ma2t_pl.adversary.config import AdversaryConfig
from ma2t_pl.injection import EndToEndModel

Group = tuple[Tensor, list[str]]


def weighted_total(losses: Mapping[str, Tensor], weights: Mapping[str, float] | None) -> Tensor:
    """``sum_j W_j L_j``; every loss needs a weight unless ``weights`` is None (all ones)."""
    if weights is None:
        return sum(losses.values())
    missing = [name for name in losses if name not in weights]
    if missing:
        raise KeyError(
            f"loss_weights has no weight for module loss(es) {', '.join(missing)}; "
            f"given: {', '.join(weights) or 'none'}"
        )
    return sum(weights[name] * loss for name, loss in losses.items())


def objective_groups(
    model: EndToEndModel,
    config: AdversaryConfig,
    losses: Mapping[str, Tensor],
    weights: Mapping[str, float] | None,
    points: Sequence[str],
) -> list[Group]:
    if config.objective == "total":
        return [(weighted_total(losses, weights), list(points))]
    if config.objective == "plan":
        return [(_loss(losses, config.plan_loss), list(points))]
    by_feeds: dict[str, list[str]] = {}
    for name in points:
        by_feeds.setdefault(model.point(name).feeds, []).append(name)
    return [(_loss(losses, feeds), names) for feeds, names in by_feeds.items()]


def _loss(losses: Mapping[str, Tensor], name: str) -> Tensor:
    if name not in losses:
        raise KeyError(
            f"the attack objective needs module loss {name!r}, but the model returned only "
            f"{', '.join(losses)}"
        )
    return losses[name]
