"""The PGD step rules, shared by the training adversary and the evaluation attacks.

``K`` steps in a ball of radius ``eps``:

- ``"paper"``: the MA2T paper's ``K = 5`` steps of ``eps / K`` (:data:`PAPER_STEPS`), the rule
  of its evaluation attacks and of the public code's training attack (``alpha = eps / steps``).
  Summed, its steps span the ball's radius exactly once. Training uses it
  (:data:`TRAINING_STEP_RULE`).
- ``"madry"``: steps of ``2.5 eps / K`` with ``K = 10`` (:data:`MADRY_STEPS`), as Madry et al.
  (2018) evaluate; the iterate can cross the ball and come back. The evaluation's default
  (:data:`DEFAULT_STEP_RULE`).
"""

from __future__ import annotations

from typing import Literal

StepRule = Literal["madry", "paper"]
STEP_RULES: tuple[str, ...] = ("madry", "paper")
DEFAULT_STEP_RULE: StepRule = "madry"
"""The evaluation attacks' step rule unless a protocol says otherwise."""
TRAINING_STEP_RULE: StepRule = "paper"
"""The training adversary's step rule (a budget may set its own ``step_size``)."""
MADRY_FACTOR = 2.5
MADRY_STEPS = 10
PAPER_STEPS = 5
"""The paper's number of steps: the training default, MI-FGSM's and the sanity checks'."""


def check_step_rule(rule: str) -> None:
    if rule not in STEP_RULES:
        raise ValueError(f"step rule must be one of {', '.join(STEP_RULES)}, got {rule!r}")


def default_steps(rule: StepRule = DEFAULT_STEP_RULE) -> int:
    """The step count ``K`` of a step rule's protocol: 10 (Madry et al.) or 5 (the paper)."""
    check_step_rule(rule)
    return MADRY_STEPS if rule == "madry" else PAPER_STEPS


def step_size(eps: float, steps: int, rule: StepRule = DEFAULT_STEP_RULE) -> float:
    """The PGD step of ``rule``: ``2.5 eps / K`` (Madry et al.) or ``eps / K`` (the paper)."""
    check_step_rule(rule)
    return (MADRY_FACTOR if rule == "madry" else 1.0) * eps / steps
