"""What the adversary may do: a budget per injection point and the settings of the inner loop.

The budgets are :class:`~ma2t_pl.adversary.budget.PointBudget` (units and defaults there); the
step of a budget without its own ``step_size`` is the paper's ``eps / steps``
(:data:`~ma2t_pl.adversary.schedules.TRAINING_STEP_RULE`). Madry's ``2.5 eps / steps`` is
stronger; set ``step_size`` explicitly to use it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from ma2t_pl.adversary.budget import PointBudget
from ma2t_pl.adversary.norms import Norm
from ma2t_pl.adversary.schedules import PAPER_STEPS
from ma2t_pl.injection import EndToEndModel

Objective = Literal["total", "sub_loss", "plan"]
OBJECTIVES: tuple[str, ...] = ("total", "sub_loss", "plan")
BnMode = Literal["eval", "train"]
BN_MODES: tuple[str, ...] = ("eval", "train")


@dataclass
class AdversaryConfig:
    """The inner maximisation: which points get noise, how many steps, on which objective.

    ``objective``: ``"total"`` maximises the DWAA-weighted sum of module losses (the paper),
    ``"sub_loss"`` moves each point's noise up the loss of the module it ``feeds`` (ablation),
    ``"plan"`` moves all noise up the planning loss named ``plan_loss``. ``momentum`` > 0 gives
    MI-FGSM steps. ``bn_mode="eval"`` runs the attack forwards with BatchNorm/dropout in eval mode;
    ``"train"`` leaves the model's modes alone (BatchNorm then updates its running statistics on
    every attack forward, as the public code does). ``keep_best`` returns the noise with the
    highest batch objective of all those evaluated (one extra forward) instead of the last one;
    the paper trains on the last one.
    """

    points: dict[str, PointBudget]
    steps: int = PAPER_STEPS
    random_start: bool = True
    momentum: float = 0.0
    objective: Objective = "total"
    bn_mode: BnMode = "eval"
    keep_best: bool = False
    plan_loss: str = "plan"

    def __post_init__(self) -> None:
        if not isinstance(self.points, Mapping) or not self.points:
            raise ValueError(
                "AdversaryConfig.points must map at least one injection point name to a budget"
            )
        points = {}
        for name, budget in self.points.items():
            if isinstance(budget, Mapping):
                budget = PointBudget(**budget)
            if not isinstance(budget, PointBudget):
                raise TypeError(
                    f"AdversaryConfig.points[{name!r}] must be a PointBudget or a mapping, "
                    f"got {type(budget).__name__}"
                )
            points[name] = budget
        self.points = points
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps <= 0:
            raise ValueError(f"AdversaryConfig.steps must be an integer > 0, got {self.steps!r}")
        if (
            isinstance(self.momentum, bool)
            or not isinstance(self.momentum, (int, float))
            or not math.isfinite(self.momentum)
            or self.momentum < 0
        ):
            raise ValueError(f"AdversaryConfig.momentum must be >= 0, got {self.momentum!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(
                f"AdversaryConfig.objective must be one of {', '.join(OBJECTIVES)}, "
                f"got {self.objective!r}"
            )
        if self.bn_mode not in BN_MODES:
            raise ValueError(
                f"AdversaryConfig.bn_mode must be one of {', '.join(BN_MODES)}, "
                f"got {self.bn_mode!r}"
            )

    def validate_for(self, model: EndToEndModel) -> None:
        """Check the point names (and the objective's losses) against what the model declares."""
        known = {p.name: p for p in model.injection_points}
        for name in self.points:
            if name not in known:
                raise ValueError(
                    f"AdversaryConfig.points[{name!r}]: {type(model).__name__} has no injection "
                    f"point {name!r}; known: {', '.join(known) or 'none'}"
                )
        modules = set(model.module_names)
        if self.objective == "plan" and self.plan_loss not in modules:
            raise ValueError(
                f"AdversaryConfig.plan_loss {self.plan_loss!r} is not a module loss of "
                f"{type(model).__name__}; modules: {', '.join(model.module_names)}"
            )
        if self.objective == "sub_loss":
            for name in self.points:
                if known[name].feeds not in modules:
                    raise ValueError(
                        f"AdversaryConfig.objective='sub_loss': injection point {name!r} feeds "
                        f"{known[name].feeds!r}, which is not a module loss of "
                        f"{type(model).__name__}; modules: {', '.join(model.module_names)}"
                    )

    def norms(self) -> dict[str, Norm]:
        return {
            name: budget.make_norm(budget.step(self.steps)) for name, budget in self.points.items()
        }
