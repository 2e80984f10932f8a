"""The ball a perturbation stays in: one budget class for training and evaluation attacks.

Budget units. The paper's image budget (l-inf 0.8, Implementation Details) is in the units of the
UniAD/VAD image pipeline: 0-255 pixels normalised with std 1, so 0.8 there is ``0.8 / 255`` in our
[0, 1] pixels (:func:`image_budget_from_paper`). The public MA2T code trains with 8/255
(``img_eps = 8``): :data:`REFERENCE_IMAGE_EPS`, the training configs' and the evaluation's
image budget. Feature points get the paper's 0.1 (:data:`FEATURE_EPS`), in the units of the
interface tensors, which the models keep at about unit variance (normalised queries/features).

Step size. Unless a budget gives one, the step follows a step rule of
:mod:`ma2t_pl.adversary.schedules` (training: the paper's ``eps / steps``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ma2t_pl.adversary.norms import DEFAULT_L1_SPARSITY, NORM_NAMES, Norm, NormName, make_norm
from ma2t_pl.adversary.schedules import TRAINING_STEP_RULE, StepRule, step_size

PAPER_IMAGE_EPS = 0.8
"""The paper's UniAD image l-inf budget, in 0-255 pixel units (std-1 normalisation)."""
REFERENCE_IMAGE_EPS = 8 / 255
"""The public MA2T code's image l-inf budget in [0, 1] pixels: our default."""
FEATURE_EPS = 0.1
"""The paper's l-inf budget for every feature (module interface) point."""


def image_budget_from_paper(eps_paper_units: float) -> float:
    """Convert an image budget of the paper (0-255 pixels, std 1) to [0, 1] pixels."""
    return eps_paper_units / 255.0


def _positive(value: Any, option: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{option} must be a number, got {value!r}")
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{option} must be a finite number > 0, got {value!r}")
    return float(value)


@dataclass
class PointBudget:
    """The ball one injection point's noise must stay in, and how far one step moves it.

    Per sample: for the images, all cameras together. ``step_size=None`` means the step of the
    attack's step rule for its number of steps. ``l1_sparsity`` is the share of coordinates an
    l1 step moves (ignored by the other norms).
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

    def step(self, steps: int, rule: StepRule = TRAINING_STEP_RULE) -> float:
        """The step of an attack of ``steps`` steps: the budget's own ``step_size``, else the
        step of ``rule``."""
        return self.step_size if self.step_size is not None else step_size(self.eps, steps, rule)

    def make_norm(self, step_size: float) -> Norm:
        """The norm of this ball with steps of ``step_size``."""
        return make_norm(self.norm, self.eps, step_size, self.l1_sparsity)
