"""What the adversary may do: a budget per injection point and the settings of the inner loop.

Budget units. The paper's image budget (l-inf 0.8, Implementation Details) is in the units of the
UniAD/VAD image pipeline: 0-255 pixels normalised with std 1, so 0.8 there is ``0.8 / 255`` in our
[0, 1] pixels (:func:`image_budget_from_paper`). The public MA2T code trains with 8/255
(``img_eps = 8``), which is our image default. Feature points get the paper's 0.1, in the units of
the interface tensors, which the models keep at about unit variance (normalised queries/features).

Step size. Unless a budget gives one, the step is ``eps / steps`` (:func:`default_step_size`): the
rule of the paper's evaluation attacks (5 steps, ``alpha = eps / 5``) and of the public code's
training attack (``alpha = eps / steps``). Madry's ``2.5 eps / steps`` is stronger; set
``step_size`` explicitly to use it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from ma2t_pl.adversary.norms import DEFAULT_L1_SPARSITY, L1, L2, NORM_NAMES, Linf, Norm, NormName
from ma2t_pl.injection import EndToEndModel, InjectionPoint

Objective = Literal["total", "sub_loss", "plan"]
OBJECTIVES: tuple[str, ...] = ("total", "sub_loss", "plan")
BnMode = Literal["eval", "train"]
BN_MODES: tuple[str, ...] = ("eval", "train")

PAPER_IMAGE_EPS = 0.8
"""The paper's UniAD image l-inf budget, in 0-255 pixel units (std-1 normalisation)."""
REFERENCE_IMAGE_EPS = 8 / 255
"""The public MA2T code's image l-inf budget in [0, 1] pixels: our default."""
FEATURE_EPS = 0.1
"""The paper's l-inf budget for every feature (module interface) point."""
DEFAULT_STEPS = 5
"""The paper's number of inner-maximisation steps."""

MODEL_NAMES: tuple[str, ...] = ("uniad_mini", "vad_mini")


def image_budget_from_paper(eps_paper_units: float) -> float:
    """Convert an image budget of the paper (0-255 pixels, std 1) to [0, 1] pixels."""
    return eps_paper_units / 255.0


def default_step_size(eps: float, steps: int) -> float:
    """``eps / steps``: the paper's and the public code's step rule."""
    return eps / steps


def _positive(value: Any, option: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{option} must be a number, got {value!r}")
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{option} must be a finite number > 0, got {value!r}")
    return float(value)


@dataclass
class PointBudget:
    """The ball one injection point's noise must stay in, and how far one step moves it.

    ``step_size=None`` means :func:`default_step_size` of the attack's steps. ``l1_sparsity`` is
    the share of coordinates an l1 step moves (ignored by the other norms).
    """

    norm: NormName
    eps: float
    step_size: float | None = None
    l1_sparsity: float = DEFAULT_L1_SPARSITY

    def __post_init__(self) -> None:
        if self.norm not in NORM_NAMES:
            raise ValueError(
                f"PointBudget.norm must be one of {', '.join(NORM_NAMES)}, got {self.norm!r}"
            )
        self.eps = _positive(self.eps, "PointBudget.eps")
        if self.step_size is not None:
            self.step_size = _positive(self.step_size, "PointBudget.step_size")
        self.l1_sparsity = _positive(self.l1_sparsity, "PointBudget.l1_sparsity")
        if self.l1_sparsity > 1:
            raise ValueError(f"PointBudget.l1_sparsity must be in (0, 1], got {self.l1_sparsity}")

    def make_norm(self, steps: int) -> Norm:
        step = self.step_size if self.step_size is not None else default_step_size(self.eps, steps)
        if self.norm == "linf":
            return Linf(self.eps, step)
        if self.norm == "l2":
            return L2(self.eps, step)
        return L1(self.eps, step, sparsity=self.l1_sparsity)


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
    steps: int = DEFAULT_STEPS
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
        return {name: budget.make_norm(self.steps) for name, budget in self.points.items()}


def default_budgets(
    model_name: str, injection_points: Iterable[InjectionPoint]
) -> dict[str, PointBudget]:
    """The paper's training budgets (l-inf) for the given points of ``uniad_mini``/``vad_mini``.

    UniAD: image points :data:`REFERENCE_IMAGE_EPS`, every feature point :data:`FEATURE_EPS`.
    VAD: the paper injects noise only into the vectorised representations, so image points get no
    budget and every feature point :data:`FEATURE_EPS`.
    """
    if model_name not in MODEL_NAMES:
        raise ValueError(
            f"default_budgets: model_name must be one of {', '.join(MODEL_NAMES)}, "
            f"got {model_name!r}"
        )
    budgets = {}
    for point in injection_points:
        if point.kind == "image":
            if model_name == "uniad_mini":
                budgets[point.name] = PointBudget("linf", REFERENCE_IMAGE_EPS)
        else:
            budgets[point.name] = PointBudget("linf", FEATURE_EPS)
    return budgets
