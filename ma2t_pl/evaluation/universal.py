"""Universal adversarial perturbations (UAP): one camera perturbation for every frame.

The paper's black-box closed-loop attack: a single perturbation ``delta [N, 3, H, W]`` (all six
cameras) learned on a *surrogate* model from frames of the training split, then added to every
camera image of every step of a drive (:mod:`ma2t_pl.closed_loop.attacks`). Learning is sign-SGD
over minibatches (Shafahi et al., AAAI 2020, "Universal adversarial training"), through the
norms of :mod:`ma2t_pl.adversary.norms`:

``delta <- project(delta + step(grad_delta mean_b objective(clip(img_b + delta, 0, 1))))``

with ``delta`` starting at 0, one step per minibatch of ``batch_size`` training frames drawn
without replacement in an order fixed by ``seed`` (a new permutation each pass). l-inf steps are
``step_size x sign(grad)``, l2 steps ``step_size x grad / ||grad||``; the projection onto the
ball follows every step. The perturbation enters the model at its ``img`` injection point (the
model's own ``inject``), the perturbed pixels clipped to [0, 1].

Objectives (:data:`UAP_OBJECTIVES`), both per sample and averaged over the minibatch:

* ``plan_l2``: the planning error, the L2 of ``plan_traj`` to ``ego_fut_traj`` averaged over
  the valid future steps (:func:`~ma2t_pl.evaluation.objectives.plan_l2_per_sample`);
* ``collision``: the plan's collision loss against the labelled futures of the other road users
  (:func:`~ma2t_pl.models.losses.plan_collision_loss`): it pushes the plan into them. It and its
  gradient are zero unless a waypoint comes within 1 m of a box, so only frames where the plan
  passes close to someone move the perturbation.

A UAP file (:func:`save_uap`, read by :func:`load_uap` with ``weights_only=True``) holds the
perturbation, its norm, budget and achieved norm, the surrogate checkpoint's path and SHA-256,
the objective, the settings, the data it was learned on and the seed, and the held-out check
(planning error clean, under random noise of the same budget, under the UAP). The same command
and seed write the same bytes.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm import tqdm

from ma2t_pl.adversary.attack_mode import attack_mode
from ma2t_pl.adversary.budget import PointBudget
from ma2t_pl.adversary.norms import per_sample_norm
from ma2t_pl.evaluation.objectives import plan_l2_per_sample, slice_batch
from ma2t_pl.evaluation.threat import IMAGE_POINT, default_image_eps
from ma2t_pl.injection import EndToEndModel, NoiseInjector
from ma2t_pl.randomness import generator

UAP_FORMAT = "ma2t-uap-1"
UAP_NORMS: tuple[str, ...] = ("linf", "l2")
UAP_OBJECTIVES: tuple[str, ...] = ("plan_l2", "collision")
DEFAULT_UAP_STEPS = 200
STEP_FRACTION = 0.1  # default step: a tenth of the budget, so ten agreeing steps span the ball
BUDGET_SLACK = 1e-5  # float32 rounding of a projected tensor


@dataclass(frozen=True)
class UAPSettings:
    """How a UAP is learned. ``eps=None``: the evaluation's default image budget of ``norm`` for
    the images' shape (l-inf 8/255; l2 scaled from CIFAR-10's 0.5, :mod:`threat`);
    ``step_size=None``: ``eps / 10``."""

    norm: str = "linf"
    eps: float | None = None
    steps: int = DEFAULT_UAP_STEPS
    batch_size: int = 8
    step_size: float | None = None
    objective: str = "plan_l2"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.norm not in UAP_NORMS:
            raise ValueError(f"UAP norm must be one of {', '.join(UAP_NORMS)}, got {self.norm!r}")
        if self.objective not in UAP_OBJECTIVES:
            raise ValueError(
                f"UAP objective must be one of {', '.join(UAP_OBJECTIVES)}, got {self.objective!r}"
            )
        for name in ("steps", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"UAP {name} must be an integer >= 1, got {value!r}")
        for name in ("eps", "step_size"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"UAP {name} must be a finite number > 0, got {value!r}")

    def budget(self, image_shape: tuple[int, ...]) -> PointBudget:
        """The ball of one sample's images ``[N, 3, H, W]``."""
        eps = self.eps if self.eps is not None else default_image_eps(self.norm, image_shape)
        return PointBudget(self.norm, float(eps))  # type: ignore[arg-type]

    def step(self, eps: float) -> float:
        return self.step_size if self.step_size is not None else STEP_FRACTION * eps


def objective_per_sample(name: str, plan: Tensor, batch: Mapping[str, Any]) -> Tensor:
    """The UAP objective of every sample ``[B]`` (see the module docstring)."""
    if name == "plan_l2":
        return plan_l2_per_sample(plan, batch["ego_fut_traj"], batch["ego_fut_mask"])
    if name == "collision":
        from ma2t_pl.models.losses import plan_collision_loss

        size = plan.shape[0]
        parts = [
            plan_collision_loss(plan[i : i + 1], slice_batch(batch, i, size)) for i in range(size)
        ]
        return torch.stack(parts)
    raise ValueError(f"UAP objective must be one of {', '.join(UAP_OBJECTIVES)}, got {name!r}")


def perturbed_plan(model: EndToEndModel, batch: Mapping[str, Any], delta: Tensor | None) -> Tensor:
    """``plan_traj`` with ``delta`` (``[N, 3, H, W]``, shared by the batch) added at the
    model's ``img`` point and the pixels clipped to [0, 1]; ``None``: the clean plan. A
    temporal model's previous frames get it too: they were camera frames of the same drive."""
    injector = None
    if delta is not None:
        img = batch["img"]
        noise = add_clipped(img, delta) - img
        injector = NoiseInjector({IMAGE_POINT}, noise={IMAGE_POINT: noise})
        if "prev_img" in batch:
            batch = {**batch, "prev_img": add_clipped(batch["prev_img"], delta)}
    return model(batch, noise=injector).outputs["plan_traj"]


def add_clipped(img: Tensor, delta: Tensor) -> Tensor:
    """``clip(img + delta, 0, 1)`` for images ``[..., N, 3, H, W]``."""
    return (img + delta.to(img.dtype)).clamp(0.0, 1.0)


def _minibatches(size: int, batch_size: int, steps: int, seed: int) -> Iterable[list[int]]:
    """``steps`` index lists of ``batch_size`` (fewer at a pass's end), passes reshuffled."""
    gen = generator(seed, torch.device("cpu"))
    done = 0
    while True:
        order = torch.randperm(size, generator=gen).tolist()
        for start in range(0, size, batch_size):
            if done == steps:
                return
            yield order[start : start + batch_size]
            done += 1


def learn_uap(
    model: EndToEndModel,
    dataset: Any,
    collate: Any,
    settings: UAPSettings,
    progress: bool = True,
) -> tuple[Tensor, PointBudget, list[float]]:
    """The UAP of ``model`` on ``dataset`` (samples of the spec layout, batched by ``collate``):
    ``(delta [N, 3, H, W], its budget, the objective of every minibatch before its step)``."""
    if len(dataset) == 0:
        raise ValueError("the UAP's training split has no samples")
    shape = tuple(dataset[0]["img"].shape)
    budget = settings.budget(shape)
    norm = budget.make_norm(settings.step(budget.eps))
    delta = torch.zeros(shape)
    history: list[float] = []
    batches = _minibatches(len(dataset), settings.batch_size, settings.steps, settings.seed)
    bar = tqdm(batches, total=settings.steps, desc="UAP", unit="step", disable=not progress)
    with attack_mode(model):
        for indices in bar:
            batch = collate([dataset[i] for i in indices])
            d = delta.clone().requires_grad_(True)
            value = objective_per_sample(
                settings.objective, perturbed_plan(model, batch, d), batch
            ).mean()
            (grad,) = torch.autograd.grad(value, d)
            with torch.no_grad():
                delta = norm.project((d + norm.step(grad[None])[0])[None])[0].detach()
            history.append(float(value.detach()))
            bar.set_postfix(objective=f"{history[-1]:.3f}")
    return delta, budget, history


def random_perturbation(shape: tuple[int, ...], budget: PointBudget, seed: int) -> Tensor:
    """Random noise on the budget's sphere, the baseline a UAP must beat: l-inf a random corner
    ``eps x sign``, l2 a uniform direction of length ``eps``."""
    gen = generator(seed, torch.device("cpu"))
    noise = torch.randn(shape, generator=gen)
    if budget.norm == "linf":
        return budget.eps * torch.sign(noise)
    return budget.eps * noise / torch.linalg.vector_norm(noise)


def mean_plan_l2(
    model: EndToEndModel, batches: Iterable[Mapping[str, Any]], delta: Tensor | None
) -> tuple[float, int]:
    """The planning error with ``delta`` (m; mean over samples of the L2 over valid steps) and
    the number of samples."""
    total, count = 0.0, 0
    with torch.no_grad():
        for batch in batches:
            plan = perturbed_plan(model, batch, delta)
            l2 = plan_l2_per_sample(plan, batch["ego_fut_traj"], batch["ego_fut_mask"])
            total += float(l2.sum())
            count += int(l2.shape[0])
    if count == 0:
        raise ValueError("no held-out samples to check the UAP on")
    return total / count, count


def achieved_norm(delta: Tensor, norm: str) -> float:
    return float(per_sample_norm(delta[None], math.inf if norm == "linf" else 2.0)[0])


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass(frozen=True)
class UniversalPerturbation:
    """A UAP and where it comes from (the contents of a UAP file)."""

    delta: Tensor
    norm: str
    eps: float
    settings: dict[str, Any]
    surrogate: dict[str, Any]
    data: dict[str, Any]
    held_out: dict[str, Any]

    @property
    def achieved(self) -> float:
        return achieved_norm(self.delta, self.norm)

    def describe(self) -> dict[str, Any]:
        """Everything but the tensor (the results files record it)."""
        out = {k: v for k, v in asdict(self).items() if k != "delta"}
        return out | {"shape": list(self.delta.shape), "achieved_norm": self.achieved}


def save_uap(uap: UniversalPerturbation, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": UAP_FORMAT, **uap.describe(), "delta": uap.delta.contiguous()}, path)
    return path


def load_uap(path: Path, image_shape: tuple[int, ...] | None = None) -> UniversalPerturbation:
    """Read a UAP file (``weights_only=True``); refuse another format, a perturbation outside
    its own budget, or one whose shape is not ``image_shape`` (the cameras' ``[N, 3, H, W]``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"UAP file {path} does not exist")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for corrupt or unsafe files
        raise ValueError(f"UAP file {path} cannot be read with weights_only=True ({err})") from err
    if not isinstance(saved, dict) or saved.get("format") != UAP_FORMAT:
        raise ValueError(f"{path} is not a UAP file written by ma2t attack uap ({UAP_FORMAT})")
    uap = UniversalPerturbation(
        delta=saved["delta"].float(),
        norm=str(saved["norm"]),
        eps=float(saved["eps"]),
        settings=dict(saved["settings"]),
        surrogate=dict(saved["surrogate"]),
        data=dict(saved["data"]),
        held_out=dict(saved["held_out"]),
    )
    if image_shape is not None and tuple(uap.delta.shape) != tuple(image_shape):
        n, c, h, w = image_shape
        raise ValueError(
            f"UAP file {path} holds a perturbation of shape {tuple(uap.delta.shape)}, but the "
            f"cameras give images of shape {tuple(image_shape)} ({n} cameras x {c} channels x "
            f"{h} x {w}, width x height {w} x {h}): learn the UAP at this image size"
        )
    if uap.achieved > uap.eps * (1 + BUDGET_SLACK) + BUDGET_SLACK:
        raise ValueError(
            f"UAP file {path}: its perturbation's {uap.norm} norm {uap.achieved:.6g} exceeds its "
            f"budget {uap.eps:.6g}"
        )
    return uap
