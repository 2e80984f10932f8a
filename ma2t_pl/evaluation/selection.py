"""Keep, per sample, the candidate perturbation with the highest damage seen so far.

Restarts, best-iterate tracking and ensembles all reduce to this: a candidate replaces the
current worst of a sample only where its objective is strictly higher.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from ma2t_pl.evaluation.objectives import Damage


def _rows(mask: Tensor, like: Tensor) -> Tensor:
    return mask.reshape((-1,) + (1,) * (like.dim() - 1))


class Worst:
    """The per-sample worst noise dict, its damage and its planning L2."""

    def __init__(self, noise: Mapping[str, Tensor], damage: Damage) -> None:
        self.noise = {k: v.detach().clone() for k, v in noise.items()}
        self.value = damage.value.detach().clone()
        self.plan_l2 = damage.plan_l2.detach().clone()

    def offer(self, noise: Mapping[str, Tensor], damage: Damage) -> Tensor:
        """Take the candidate where it is worse; returns the per-sample mask of takeovers."""
        better = damage.value.detach() > self.value
        for name, delta in noise.items():
            self.noise[name] = torch.where(_rows(better, delta), delta.detach(), self.noise[name])
        self.value = torch.where(better, damage.value.detach(), self.value)
        self.plan_l2 = torch.where(better, damage.plan_l2, self.plan_l2)
        return better
