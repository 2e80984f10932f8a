"""Per-sample damage: the objective an evaluation attack maximises, one value per sample.

The models return batch-mean module losses, so a batch forward cannot say which sample an attack
hurt most, yet restarts and ensembles must keep the worst perturbation *per sample*. We evaluate
the objective on batch slices of one sample each (B forwards of batch 1) and use those values
both for the ascent and for the selection:

- exact per sample: a batch-1 loss is that sample's own loss, with no coupling through
  batch-level normalisers (the number of matched boxes or valid steps of the whole batch);
- one forward serves both: the gradient of ``sum_i value_i`` is each sample's own gradient
  (no 1/B factor), and the same values pick the best iterate, restart and ensemble member, so
  best-point tracking (APGD, Square) costs no extra forward;
- cost: B batch-1 forwards instead of one batch-B forward; on CPU that is about the same
  compute, on a GPU it loses batching, but UniAD/VAD evaluate with batch 1 per GPU anyway.

The alternative (ascend on the batch mean, then B extra batch-1 forwards per restart only to
select) would be cheaper on a GPU for PGD, but APGD and Square need per-sample values at every
iteration, where it would cost more. In attack mode (BatchNorm and dropout in eval) the samples
of a batch do not interact, so a slice sees exactly what it would see in the batch.

Objectives: ``"total"`` is ``sum_j W_j L_j`` (all weights 1 unless given, no DWAA at evaluation)
and ``"plan"`` the planning module loss. Every evaluation also returns the planning L2 per sample
(``outputs["plan_traj"]`` against ``ego_fut_traj`` on valid steps), the quantity the paper
reports.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Literal, NamedTuple

import torch
from torch import Tensor

from ma2t_pl.adversary.objectives import weighted_total
from ma2t_pl.injection import EndToEndModel, NoiseInjector

ObjectiveName = Literal["total", "plan"]
OBJECTIVES: tuple[str, ...] = ("total", "plan")
PLAN_LOSS = "plan"


class Damage(NamedTuple):
    """Objective per sample ``[B]`` (with a graph when asked) and planning L2 per sample."""

    value: Tensor
    plan_l2: Tensor


Evaluate = Callable[[Mapping[str, Tensor] | None, bool], Damage]
"""``evaluate(noise, need_grad)``: the damage of a noise dict (``None`` = clean)."""


def check_objective(objective: str) -> None:
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")


def batch_size(batch: Mapping[str, Any]) -> int:
    if "img" not in batch:
        raise KeyError("the batch has no 'img' entry (images [B, N, 3, H, W])")
    return int(batch["img"].shape[0])


def slice_batch(batch: Mapping[str, Any], index: int, size: int) -> dict[str, Any]:
    """Sample ``index`` of a collated batch: batch-first tensors and lists are cut to length 1."""
    out = {}
    for key, value in batch.items():
        if (
            isinstance(value, Tensor)
            and value.dim() > 0
            and value.shape[0] == size
            or isinstance(value, (list, tuple))
            and len(value) == size
        ):
            out[key] = value[index : index + 1]
        else:
            out[key] = value
    return out


def plan_l2_per_sample(plan_traj: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean L2 over the valid future steps of each sample, ``[B]`` (0 where none is valid)."""
    mask = mask.to(plan_traj.dtype)
    err = torch.linalg.vector_norm(plan_traj - target, dim=-1) * mask
    return err.sum(dim=1) / mask.sum(dim=1).clamp(min=1.0)


def damage_evaluator(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    objective: ObjectiveName,
    weights: Mapping[str, float] | None = None,
) -> Evaluate:
    """An :data:`Evaluate` for ``model`` on ``batch`` (call it inside ``attack_mode``)."""
    check_objective(objective)
    size = batch_size(batch)
    slices = [slice_batch(batch, i, size) for i in range(size)]

    def evaluate(noise: Mapping[str, Tensor] | None, need_grad: bool) -> Damage:
        values, plans = [], []
        with torch.set_grad_enabled(need_grad):
            for i, part in enumerate(slices):
                injector = None
                if noise is not None:
                    injector = NoiseInjector(
                        set(noise), noise={k: v[i : i + 1] for k, v in noise.items()}
                    )
                out = model(part, noise=injector)
                values.append(_objective(out.losses, objective, weights, model))
                plans.append(_plan_l2(out.outputs, part, model))
        return Damage(torch.stack(values), torch.cat(plans).detach())

    return evaluate


def _objective(
    losses: Mapping[str, Tensor],
    objective: str,
    weights: Mapping[str, float] | None,
    model: EndToEndModel,
) -> Tensor:
    if not losses:
        raise ValueError(
            f"{type(model).__name__} returned no losses: the batch needs the training targets "
            "for a loss-based attack objective"
        )
    if objective == "total":
        return weighted_total(losses, weights)
    if PLAN_LOSS not in losses:
        raise KeyError(
            f"objective 'plan' needs module loss {PLAN_LOSS!r}; {type(model).__name__} returned "
            f"{', '.join(losses)}"
        )
    return losses[PLAN_LOSS]


def _plan_l2(outputs: Mapping[str, Any], part: Mapping[str, Any], model: EndToEndModel) -> Tensor:
    if "plan_traj" not in outputs:
        raise KeyError(f"{type(model).__name__} outputs have no 'plan_traj' [B, T, 2]")
    return plan_l2_per_sample(outputs["plan_traj"], part["ego_fut_traj"], part["ego_fut_mask"])
