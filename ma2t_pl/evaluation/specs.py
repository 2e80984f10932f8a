"""What an evaluation runs: the attack columns (:class:`AttackSpec`), their shared settings
(:class:`AttackSettings`) and the parsing of ``--attacks``, ``--adaptive`` and ``--corruptions``.

Attacks come in seven kinds:

- ``clean``: the batch as is;
- ``input``: an input condition of :mod:`~ma2t_pl.evaluation.conditions` (``camera_shuffle``:
  every sample sees the cameras of a sample of another scene, drawn once over the evaluated val
  samples; ``grey``: every pixel 0.5), how much the model looks at its cameras;
- ``image``: an :data:`~ma2t_pl.evaluation.ATTACKS` entry; the model sees ``adv_img``;
- ``adaptive``: :func:`~ma2t_pl.evaluation.adaptive_attack`; its noise at every injection point
  goes in through a :class:`NoiseInjector`;
- ``corruption``: :class:`~ma2t_pl.evaluation.CorruptImages` at one severity;
- ``transfer``: a perturbation stored on disk by :mod:`ma2t_pl.evaluation.transfer` (black box);
- ``reference``: :func:`~ma2t_pl.evaluation.sanity.reference_pgd`, a plain PGD with fixed
  settings, added by ``sanity=True`` to check that no plain attack beats the evaluation.

Protocol (:attr:`AttackSettings.protocol`, recorded in ``results["settings"]`` and printed above
every table): ``"madry"`` (the default) runs PGD and the adaptive attacks with steps of
``2.5 eps / K``, ``K = 10``; ``"paper"`` is the MA2T paper's protocol, ``eps / K`` with ``K = 5``.
APGD (alone and in the ensemble) runs AutoAttack's 100 iterations with one restart in both.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ma2t_pl.adversary.schedules import (
    DEFAULT_STEP_RULE,
    MADRY_FACTOR,
    StepRule,
    check_step_rule,
    default_steps,
)
from ma2t_pl.evaluation.adaptive import ADAPTIVE_ATTACKS
from ma2t_pl.evaluation.apgd import APGD_RESTARTS, APGD_STEPS
from ma2t_pl.evaluation.attacks import ATTACKS
from ma2t_pl.evaluation.conditions import CONDITIONS
from ma2t_pl.evaluation.corruptions import CORRUPTIONS, SEVERITIES
from ma2t_pl.evaluation.objectives import OBJECTIVES, ObjectiveName
from ma2t_pl.evaluation.white_box import DEFAULT_RESTARTS

AttackKind = Literal["clean", "input", "image", "adaptive", "corruption", "transfer", "reference"]
FIXED_OBJECTIVE = ("apgd_total", "apgd_plan")  # these attacks choose their own objective
QUERY_ATTACKS = ("square",)  # their ``steps`` is a query budget
STEP_RULE_ATTACKS = ("pgd_linf", "pgd_l2", "pgd_l1", "autoattack")  # they take ``step_rule``
APGD_ATTACKS = ("apgd_total", "apgd_plan")


@dataclass(frozen=True)
class AttackSpec:
    """One column of the results: what perturbs the inputs, and its label."""

    label: str
    kind: AttackKind
    name: str = ""
    severity: int = 0
    store: Path | None = None


@dataclass(frozen=True)
class AttackSettings:
    """Shared attack options; ``None`` keeps each attack's own default.

    ``protocol`` is the step rule of PGD and the adaptive attacks (module docstring);
    ``steps`` their ``K`` (default: the protocol's, 10 or 5; MI-FGSM's default stays 5);
    ``apgd_steps`` APGD's iterations (default 100). ``restarts``, when given, applies to every
    attack (default 5, APGD 1).
    """

    steps: int | None = None
    restarts: int | None = None
    square_queries: int | None = None
    objective: ObjectiveName = "total"
    seed: int = 0
    protocol: StepRule = DEFAULT_STEP_RULE
    apgd_steps: int | None = None

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(
                f"objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}"
            )
        check_step_rule(self.protocol)
        for key in ("steps", "restarts", "square_queries", "apgd_steps"):
            value = getattr(self, key)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"attack {key} must be an integer >= 1, got {value!r}")

    @property
    def pgd_steps(self) -> int:
        """``K`` of PGD and the adaptive attacks."""
        return self.steps if self.steps is not None else default_steps(self.protocol)

    def describe(self) -> dict[str, Any]:
        """The protocol as ``results["settings"]`` records it, with one line for the tables."""
        k = self.pgd_steps
        restarts = self.restarts if self.restarts is not None else DEFAULT_RESTARTS
        apgd_steps = self.apgd_steps if self.apgd_steps is not None else APGD_STEPS
        apgd_restarts = self.restarts if self.restarts is not None else APGD_RESTARTS
        rule = (
            f"Madry et al.'s PGD steps of {MADRY_FACTOR:g} eps / K"
            if self.protocol == "madry"
            else "the MA2T paper's PGD steps of eps / K"
        )
        line = (
            f"Attack protocol: {self.protocol} ({rule}, K = {k}, {restarts} restart(s), also "
            f"for the adaptive attacks; APGD {apgd_steps} iterations, {apgd_restarts} "
            f"restart(s); objective {self.objective}; training uses eps / K)"
        )
        return {
            "protocol": self.protocol,
            "pgd_steps": k,
            "pgd_restarts": restarts,
            "apgd_steps": apgd_steps,
            "apgd_restarts": apgd_restarts,
            "description": line,
        }


def parse_attacks(
    attacks: str | Sequence[str] = "clean",
    adaptive: str | Sequence[str] = (),
    corruptions: str | Sequence[str] = (),
) -> list[AttackSpec]:
    """The attack list of ``--attacks``, ``--adaptive`` and ``--corruptions`` (``name:1-5``).

    ``--attacks`` also takes the input conditions (:data:`~ma2t_pl.evaluation.conditions.CONDITIONS`).
    """
    specs: list[AttackSpec] = []
    for name in _items(attacks):
        if name == "clean":
            specs.append(AttackSpec("clean", "clean"))
        elif name in CONDITIONS:
            specs.append(AttackSpec(name, "input", name))
        elif name in ATTACKS:
            specs.append(AttackSpec(name, "image", name))
        else:
            known = ", ".join(["clean", *CONDITIONS, *ATTACKS])
            raise ValueError(f"--attacks: unknown attack {name!r}; known: {known}")
    for name in _items(adaptive):
        if name not in ADAPTIVE_ATTACKS:
            raise ValueError(
                f"--adaptive: unknown adaptive attack {name!r}; known: {', '.join(ADAPTIVE_ATTACKS)}"
            )
        specs.append(AttackSpec(name, "adaptive", name))
    for item in _items(corruptions):
        name, severities = _corruption_item(item)
        specs.extend(AttackSpec(f"{name}:{s}", "corruption", name, s) for s in severities)
    labels = [s.label for s in specs]
    repeated = sorted({x for x in labels if labels.count(x) > 1})
    if repeated:
        raise ValueError(f"attack list names {repeated} more than once")
    if not specs:
        raise ValueError("the attack list is empty: give at least 'clean' or one attack")
    return specs


def _items(value: str | Sequence[str]) -> list[str]:
    parts = value.split(",") if isinstance(value, str) else list(value)
    return [p.strip() for p in parts if p.strip()]


def _corruption_item(item: str) -> tuple[str, list[int]]:
    name, _, levels = item.partition(":")
    if name not in CORRUPTIONS:
        raise ValueError(
            f"--corruptions: unknown corruption {name!r}; known: {', '.join(CORRUPTIONS)}"
        )
    levels = levels or "1-5"
    low, _, high = levels.partition("-")
    try:
        severities = list(range(int(low), int(high or low) + 1))
    except ValueError:
        severities = []
    if not severities or any(s not in SEVERITIES for s in severities):
        raise ValueError(
            f"--corruptions: {item!r} needs severities 'N' or 'N-M' within 1-5 (e.g. contrast:1-5)"
        )
    return name, severities


def image_attack_kwargs(name: str, settings: AttackSettings, seed: int) -> dict[str, Any]:
    """The keyword arguments of ``ATTACKS[name]`` for these settings."""
    kwargs: dict[str, Any] = {"seed": seed}
    if name not in FIXED_OBJECTIVE:
        kwargs["objective"] = settings.objective
    if name in QUERY_ATTACKS:
        if settings.square_queries is not None:
            kwargs["steps"] = settings.square_queries
    elif name in APGD_ATTACKS:
        if settings.apgd_steps is not None:
            kwargs["steps"] = settings.apgd_steps
    elif name in STEP_RULE_ATTACKS:
        kwargs["steps"] = settings.pgd_steps
    elif name != "fgsm" and settings.steps is not None:
        kwargs["steps"] = settings.steps
    if name in STEP_RULE_ATTACKS:
        kwargs["step_rule"] = settings.protocol
    if settings.restarts is not None:
        kwargs["restarts"] = settings.restarts
    if name == "autoattack":
        if settings.square_queries is not None:
            kwargs["square_queries"] = settings.square_queries
        if settings.apgd_steps is not None:
            kwargs["apgd_steps"] = settings.apgd_steps
        if settings.restarts is not None:
            kwargs["apgd_restarts"] = settings.restarts
    return kwargs


def attack_objective(spec: AttackSpec, settings: AttackSettings) -> str | None:
    """The objective an attack maximises (its ``damage``); None for inputs it does not attack."""
    if spec.kind in ("image", "reference"):
        return {"apgd_total": "total", "apgd_plan": "plan"}.get(spec.name, settings.objective)
    if spec.kind == "adaptive":
        return "plan" if ADAPTIVE_ATTACKS[spec.name] == "plan" else "total"
    return None
