"""What the adversary may do: a budget per injection point and the settings of the inner loop.

The budgets are :class:`~ma2t_pl.adversary.budget.PointBudget` (units and defaults there); the
step of a budget without its own ``step_size`` is the paper's ``eps / steps``
(:data:`~ma2t_pl.adversary.schedules.TRAINING_STEP_RULE`) unless ``step_factor`` or the
schedule says otherwise. Madry's ``2.5 eps / steps`` is stronger; set ``step_size`` explicitly
to use it.

The inner-loop schedule (``schedule``) says how the noise of a training step is found:

- ``"pgd"``: ``steps`` projected steps from a random start (or zero), every step; the paper.
- ``"fgsm_rs"``: one step of ``step_factor * eps`` (default 1.25, Wong et al. 2020) from a
  uniform random start in the ball, then the projection. For an l2 or l1 point the step is the
  norm's own step (a normalised-gradient step, or a sparse sign step) whose l2 or l1 length is
  ``1.25 eps``, then the projection onto that ball: the same overshoot-and-project as l-inf's.
- ``"free"``: no inner loop (Shafahi et al. 2019). Each minibatch is trained ``replays`` times
  in a row; each replay's one forward and backward gives the parameter gradients and the noise
  gradient, the noise takes one step of ``step_factor * eps`` (default 1.0) and is projected,
  and is carried to the next replay and the next batch (:mod:`ma2t_pl.adversary.free`).
- ``"warm_start"``: PGD whose start is each sample's final noise of its previous visit (ATTA,
  Zheng et al. 2020), a random start on its first visit (:mod:`ma2t_pl.adversary.warm_start`);
  ``warm_memory_gb`` bounds the store in memory, entries beyond it go to ``warm_spill_dir``.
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
Schedule = Literal["pgd", "fgsm_rs", "free", "warm_start"]
SCHEDULES: tuple[str, ...] = ("pgd", "fgsm_rs", "free", "warm_start")
DEFAULT_STEP_FACTORS: dict[str, float] = {"fgsm_rs": 1.25, "free": 1.0}
"""The step as a multiple of eps of the single-step schedules: Wong et al.'s 1.25 eps, and
Shafahi et al.'s step of eps."""
DEFAULT_REPLAYS = 4
DEFAULT_WARM_MEMORY_GB = 2.0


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

    ``schedule`` picks the inner loop (module docstring). ``step_factor``: the step as a multiple
    of eps for points without their own ``step_size`` (None: ``eps / steps`` for ``pgd`` and
    ``warm_start``, 1.25 for ``fgsm_rs``, 1.0 for ``free``). ``fgsm_rs`` and ``free`` take one
    step per forward, so ``steps`` does not apply to them. ``replays`` (``free`` only): how many
    times each minibatch is trained. ``warm_memory_gb`` and ``warm_spill_dir`` (``warm_start``
    only): the in-memory bound of the noise store and the folder for entries beyond it (None:
    a temporary folder).
    """

    points: dict[str, PointBudget]
    steps: int = PAPER_STEPS
    random_start: bool = True
    momentum: float = 0.0
    objective: Objective = "total"
    bn_mode: BnMode = "eval"
    keep_best: bool = False
    plan_loss: str = "plan"
    schedule: Schedule = "pgd"
    step_factor: float | None = None
    replays: int = DEFAULT_REPLAYS
    warm_memory_gb: float = DEFAULT_WARM_MEMORY_GB
    warm_spill_dir: str | None = None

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
        self._check_schedule()

    def _check_schedule(self) -> None:
        if self.schedule not in SCHEDULES:
            raise ValueError(
                f"AdversaryConfig.schedule must be one of {', '.join(SCHEDULES)}, "
                f"got {self.schedule!r}"
            )
        if self.step_factor is not None:
            self.step_factor = _positive_number(self.step_factor, "AdversaryConfig.step_factor")
        if isinstance(self.replays, bool) or not isinstance(self.replays, int) or self.replays < 1:
            raise ValueError(
                f"AdversaryConfig.replays must be an integer >= 1, got {self.replays!r}"
            )
        self.warm_memory_gb = _positive_number(
            self.warm_memory_gb, "AdversaryConfig.warm_memory_gb"
        )
        if self.schedule == "fgsm_rs" and not self.random_start:
            raise ValueError(
                "AdversaryConfig.schedule='fgsm_rs' needs random_start: true (the random start "
                "is what keeps a single step from overfitting; for plain FGSM use schedule "
                "'pgd' with steps 1)"
            )
        if self.schedule == "free":
            clashes = [
                f"{name}={getattr(self, name)!r}"
                for name, allowed in (
                    ("momentum", 0.0),
                    ("keep_best", False),
                    ("objective", "total"),
                )
                if getattr(self, name) != allowed
            ]
            if clashes:
                raise ValueError(
                    "AdversaryConfig.schedule='free' takes the noise gradient from the training "
                    "backward of the total loss, so it needs momentum 0, keep_best false and "
                    f"objective 'total'; got {', '.join(clashes)}"
                )

    @property
    def inner_steps(self) -> int:
        """Noise steps per training step: ``steps``, or 1 for ``fgsm_rs`` and ``free``."""
        return 1 if self.schedule in ("fgsm_rs", "free") else self.steps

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
        """Each point's norm with its step: its own ``step_size``, else ``step_factor * eps``,
        else the schedule's default (the paper's ``eps / steps`` for ``pgd``)."""
        factor = self.step_factor
        if factor is None:
            factor = DEFAULT_STEP_FACTORS.get(self.schedule)
        norms = {}
        for name, budget in self.points.items():
            if budget.step_size is None and factor is not None:
                step = factor * budget.eps
            else:
                step = budget.step(self.inner_steps)
            norms[name] = budget.make_norm(step)
        return norms


def _positive_number(value: object, option: str) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or value <= 0
    ):
        raise ValueError(f"{option} must be a finite number > 0, got {value!r}")
    return float(value)
