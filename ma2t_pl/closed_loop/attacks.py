"""Camera attacks in the closed loop: what a model policy's images go through at every keyframe.

``ma2t closed-loop --attack`` values (:func:`parse_attack`), each a row per checkpoint:

* ``clean``: the cameras as rendered;
* ``uap:FILE``: black box, the paper's: the universal perturbation of FILE (``ma2t attack uap``,
  learned on a surrogate) added to every camera at every keyframe, pixels clipped to [0, 1];
* ``pgd_linf`` / ``pgd_l2`` ``[:eps=EPS][:steps=K]``: white box, per-keyframe PGD on the driving
  model itself (:func:`~ma2t_pl.evaluation.white_box.ascend`, the open-loop evaluation's step
  rule: ``K = 10`` steps of ``2.5 eps / K``, from the clean image, the worst iterate kept), with
  the evaluation's default budgets (l-inf 8/255, l2 by the image size). Its objective is the
  planning error: the L2 of the model's plan to the plan of the world's expert from the same
  true state (:class:`~ma2t_pl.closed_loop.policies.ExpertPolicy`, whose driving made the
  training data's ``ego_fut_traj``), averaged over the six waypoints;
* ``corruption:NAME[:SEVERITY]``: a natural corruption of :mod:`ma2t_pl.evaluation.corruptions`
  (severity 1-5, default 3) on every camera at every keyframe.

Random draws (the corruptions' noise) are seeded by the attack seed, the route and the keyframe,
so a run repeats exactly. Attacks apply to model policies only; the reference rows (expert,
blind, constant velocity) are never attacked. This module imports torch only inside the attacks
themselves: the reference policies' workers never load it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import Tensor

    from ma2t_pl.closed_loop.sensing import Observation

DEFAULT_SEVERITY = 3
PGD_NORMS = {"pgd_linf": "linf", "pgd_l2": "l2"}
PGD_OPTIONS = ("eps", "steps")
SYNTAX = (
    "clean, uap:FILE, pgd_linf[:eps=EPS][:steps=K], pgd_l2[:eps=EPS][:steps=K] or "
    "corruption:NAME[:SEVERITY]"
)


def _error(text: str, why: str) -> ValueError:
    return ValueError(f"--attack {text}: {why}")


@dataclass(frozen=True)
class CameraAttackSpec:
    """One ``--attack`` value, parsed (picklable: a pool worker builds the attack from it).

    ``kind`` is ``clean``, ``uap``, ``pgd`` or ``corruption``. :meth:`resolve` fills in what
    the image size decides (the PGD defaults) and what the UAP file holds (its norm and budget).
    """

    text: str
    kind: str
    path: str | None = None
    norm: str | None = None
    eps: float | None = None
    steps: int | None = None
    corruption: str | None = None
    severity: int = DEFAULT_SEVERITY
    seed: int = 0

    @property
    def label(self) -> str:
        """What the table's row name adds to the checkpoint's name."""
        if self.kind == "clean":
            return "clean"
        if self.kind == "uap":
            return f"+ UAP {self.norm} {format_eps(self.eps, self.norm)}"
        if self.kind == "pgd":
            return f"+ PGD-{self.norm} {format_eps(self.eps, self.norm)}"
        return f"+ {self.corruption} {self.severity}"

    def resolve(self, image_shape: tuple[int, ...]) -> CameraAttackSpec:
        """The spec with the budgets filled in for images ``[N, 3, H, W]``; a UAP file is read
        and refused unless its perturbation has that shape."""
        if self.kind == "uap":
            from ma2t_pl.evaluation.universal import load_uap

            uap = load_uap(Path(str(self.path)), image_shape)
            return dataclasses.replace(self, norm=uap.norm, eps=uap.eps)
        if self.kind == "pgd":
            from ma2t_pl.evaluation.threat import default_image_eps
            from ma2t_pl.evaluation.white_box import default_steps

            eps = self.eps if self.eps is not None else default_image_eps(self.norm, image_shape)
            steps = self.steps if self.steps is not None else default_steps()
            return dataclasses.replace(self, eps=eps, steps=steps)
        return self

    def describe(self) -> dict[str, Any]:
        """The attack as ``results.json`` records it, with a sentence for the table."""
        out: dict[str, Any] = {"attack": self.text, "kind": self.kind, "seed": self.seed}
        if self.kind == "clean":
            return out | {"description": "the cameras as rendered (no attack)"}
        if self.kind == "uap":
            from ma2t_pl.evaluation.universal import file_sha256, load_uap

            path = Path(str(self.path))
            uap = load_uap(path).describe()
            uap["settings"].pop("objective_by_step", None)
            surrogate = Path(str(uap["surrogate"].get("checkpoint", "?")))
            sentence = (
                f"black box: the UAP {path.name} ({uap['norm']} {format_eps(uap['eps'], uap['norm'])}, "
                f"learned on {surrogate}, objective {uap['settings'].get('objective')}) on "
                "every camera at every keyframe"
            )
            return out | {"file": str(path), "sha256": file_sha256(path), "uap": uap,
                          "description": sentence}  # fmt: skip
        if self.kind == "pgd":
            from ma2t_pl.evaluation.white_box import DEFAULT_STEP_RULE, step_size

            assert self.eps is not None and self.steps is not None, "resolve() first"
            step = step_size(self.eps, self.steps, DEFAULT_STEP_RULE)
            sentence = (
                f"white box: PGD-{self.norm} {format_eps(self.eps, self.norm)} on this model at "
                f"every keyframe, {self.steps} steps of {step:.4g} ({DEFAULT_STEP_RULE} rule), "
                "maximising the plan's L2 to the expert's plan"
            )
            return out | {
                "norm": self.norm,
                "eps": self.eps,
                "steps": self.steps,
                "step_size": step,
                "step_rule": DEFAULT_STEP_RULE,
                "objective": "plan L2 to the expert's plan",
                "description": sentence,
            }
        sentence = f"{self.corruption}, severity {self.severity}, on every camera at every keyframe"
        return out | {
            "corruption": self.corruption,
            "severity": self.severity,
            "description": sentence,
        }

    def build(self, image_shape: tuple[int, ...]) -> CameraAttack | None:
        """The attack a model policy runs (None for ``clean``)."""
        if self.kind == "clean":
            return None
        if self.kind == "uap":
            from ma2t_pl.evaluation.universal import load_uap

            return UAPCameras(load_uap(Path(str(self.path)), image_shape).delta)
        spec = self.resolve(image_shape)
        if spec.kind == "pgd":
            assert spec.norm is not None and spec.eps is not None and spec.steps is not None
            return PGDCameras(spec.norm, spec.eps, spec.steps)
        assert spec.corruption is not None
        return CorruptCameras(spec.corruption, spec.severity, spec.seed)


def format_eps(eps: float | None, norm: str | None) -> str:
    """An l-inf budget of a whole number of 0-255 levels as ``8/255``, others to 3 digits."""
    if eps is None:
        return "?"
    levels = eps * 255
    if norm == "linf" and abs(levels - round(levels)) < 1e-6 and round(levels) > 0:
        return f"{round(levels)}/255"
    return f"{eps:.3g}"


def parse_attack(text: str, seed: int = 0) -> CameraAttackSpec:
    """One ``--attack`` value; a bad one is a ``ValueError`` naming ``--attack`` and the value."""
    name, _, rest = text.partition(":")
    if name == "clean":
        if rest:
            raise _error(text, "clean takes no options")
        return CameraAttackSpec(text, "clean", seed=seed)
    if name == "uap":
        if not rest:
            raise _error(text, "give the UAP file: uap:FILE (written by ma2t attack uap)")
        return CameraAttackSpec(text, "uap", path=rest, seed=seed)
    if name in PGD_NORMS:
        options = _pgd_options(text, rest)
        return CameraAttackSpec(text, "pgd", norm=PGD_NORMS[name], seed=seed, **options)
    if name == "corruption":
        from ma2t_pl.evaluation.corruptions import CORRUPTIONS, SEVERITIES

        corruption, _, level = rest.partition(":")
        if corruption not in CORRUPTIONS:
            raise _error(
                text, f"unknown corruption {corruption!r}; known: {', '.join(CORRUPTIONS)}"
            )
        severity = DEFAULT_SEVERITY
        if level:
            try:
                severity = int(level)
            except ValueError:
                severity = -1
            if severity not in SEVERITIES:
                raise _error(text, f"the severity must be 1-5, got {level!r}")
        return CameraAttackSpec(text, "corruption", corruption=corruption, severity=severity,
                                seed=seed)  # fmt: skip
    raise _error(text, f"unknown attack {name!r}; give {SYNTAX}")


def _pgd_options(text: str, rest: str) -> dict[str, Any]:
    from ma2t_pl.evaluation.threat import parse_eps

    options: dict[str, Any] = {}
    for item in filter(None, rest.split(":")):
        key, eq, value = item.partition("=")
        if not eq or key not in PGD_OPTIONS:
            raise _error(text, f"unknown option {item!r}; PGD takes eps=EPS (e.g. 8/255), steps=K")
        if key in options:
            raise _error(text, f"{key} is given twice")
        try:
            if key == "eps":
                options["eps"] = parse_eps(value)
            else:
                options["steps"] = int(value)
                if options["steps"] < 1:
                    raise ValueError
        except ValueError:
            what = "a number > 0 or a fraction like 8/255" if key == "eps" else "an integer >= 1"
            raise _error(text, f"{key} must be {what}, got {value!r}") from None
    return options


def keyframe_seed(seed: int, obs: Observation) -> int:
    """The seed of one keyframe of one route: the same draws on every run and in every worker."""
    spec = obs.loop.route.spec
    return (((seed * 1_000_003 + spec.seed) * 10_007 + spec.index) * 1_009 + obs.keyframe) % 2**63


class CameraAttack:
    """The interface: the attacked images ``[1, N, 3, H, W]`` of a keyframe's batch."""

    def __call__(self, model: Any, batch: dict[str, Tensor], obs: Observation) -> Tensor:
        raise NotImplementedError


class UAPCameras(CameraAttack):
    """The same perturbation on every camera image, pixels clipped to [0, 1]."""

    def __init__(self, delta: Tensor) -> None:
        self.delta = delta

    def __call__(self, model: Any, batch: dict[str, Tensor], obs: Observation) -> Tensor:
        from ma2t_pl.evaluation.universal import add_clipped

        return add_clipped(batch["img"], self.delta)


class CorruptCameras(CameraAttack):
    """A natural corruption of every camera image, drawn anew at every keyframe."""

    def __init__(self, name: str, severity: int, seed: int) -> None:
        self.name, self.severity, self.seed = name, severity, seed

    def __call__(self, model: Any, batch: dict[str, Tensor], obs: Observation) -> Tensor:
        from ma2t_pl.evaluation.corruptions import corrupt

        return corrupt(batch["img"], self.name, self.severity, keyframe_seed(self.seed, obs))


class PGDCameras(CameraAttack):
    """White-box PGD on the driving model at this keyframe, away from the expert's plan."""

    def __init__(self, norm: str, eps: float, steps: int) -> None:
        self.norm, self.eps, self.steps = norm, eps, steps

    def __call__(self, model: Any, batch: dict[str, Tensor], obs: Observation) -> Tensor:
        import torch

        from ma2t_pl.adversary.attack_mode import attack_mode
        from ma2t_pl.adversary.budget import PointBudget
        from ma2t_pl.adversary.schedules import DEFAULT_STEP_RULE
        from ma2t_pl.closed_loop.policies import ExpertPolicy
        from ma2t_pl.evaluation.threat import IMAGE_POINT
        from ma2t_pl.evaluation.white_box import ascend

        clean = batch["img"]
        reference = torch.as_tensor(ExpertPolicy().plan(obs), dtype=clean.dtype)[None]
        budget = PointBudget(self.norm, self.eps)  # type: ignore[arg-type]
        norm = budget.make_norm(budget.step(self.steps, DEFAULT_STEP_RULE))
        with attack_mode(model):
            evaluate = plan_error_evaluator(model, batch, reference)
            worst, _ = ascend(
                evaluate, clean, norm, self.steps, restarts=1, seed=0,
                clean_damage=evaluate(None, False), first_from_clean=True,
            )  # fmt: skip
        return (clean + worst.noise[IMAGE_POINT]).detach()


def plan_error_evaluator(model: Any, batch: dict[str, Tensor], reference: Tensor) -> Any:
    """An :data:`~ma2t_pl.evaluation.objectives.Evaluate`: the plan's mean L2 to ``reference``
    ``[1, 6, 2]`` (all waypoints), with the noise at the model's ``img`` point."""
    import torch

    from ma2t_pl.evaluation.objectives import Damage, plan_l2_per_sample
    from ma2t_pl.injection import NoiseInjector

    mask = torch.ones(reference.shape[:2], dtype=reference.dtype)

    def evaluate(noise: dict[str, Tensor] | None, need_grad: bool) -> Damage:
        with torch.set_grad_enabled(need_grad):
            injector = None if noise is None else NoiseInjector(set(noise), noise=noise)
            plan = model(batch, noise=injector).outputs["plan_traj"]
            value = plan_l2_per_sample(plan, reference, mask)
        return Damage(value, value.detach())

    return evaluate
