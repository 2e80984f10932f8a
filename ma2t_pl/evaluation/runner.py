"""The evaluation loop: one model, one split, clean and attacked task metrics for every attack.

Design: the loop is a :class:`LightningModule` (:class:`AttackedEvaluation`) run by
``Trainer(inference_mode=False).validate`` on the datamodule's val scenes (in scene order). Each
validation step perturbs the batch once per attack, runs the model on the perturbed inputs under
``no_grad`` and updates that attack's own fresh metric collection. Lightning gives the progress
bar and ``limit_val_batches``. Under DDP the datamodule gives each rank whole scenes (none
repeated) and every number (task metrics, attack damage, sample counts, per-sample planning L2,
seconds summed over ranks) comes from torchmetrics states reduced at ``compute``; both paths are
tested (``tests/evaluation/test_evaluate_ddp.py`` runs ``scripts/evaluate_ddp_check.py``, which
requires identical numbers with 1 and 2 processes). They match exactly when the batches match,
i.e. when every val scene's length is a multiple of the batch size (a single-process batch can
otherwise straddle two scenes, which changes that batch's attack seed and random start). Two
DDP cases are refused alike on every rank: ``limit_batches`` (Lightning counts it per rank, so
it would judge other samples than a single process) and a rank without val batches (Lightning
skips the loop there and the other ranks would wait forever in the reduction).

Attacks (:class:`AttackSpec`) come in seven kinds:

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

Determinism: an attack's seed for a batch mixes the run seed with the scene and frame index of
the batch's first sample, so it does not depend on how many batches came before; with a fixed
batch size and seed a run repeats exactly. Attack damage (the objective each attack maximises)
and the per-sample planning L2 of the final forward are kept next to the task metrics.
"""

from __future__ import annotations

import functools
import importlib
import math
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_only
from torch import Tensor, nn
from torchmetrics import Metric

from ma2t_pl.adversary.schedules import (
    DEFAULT_STEP_RULE,
    MADRY_FACTOR,
    StepRule,
    check_step_rule,
    default_steps,
)
from ma2t_pl.checkpoints import MODEL_CLASS_KEY, load_checkpoint, load_model_weights
from ma2t_pl.evaluation.adaptive import ADAPTIVE_ATTACKS, adaptive_attack
from ma2t_pl.evaluation.apgd import APGD_RESTARTS, APGD_STEPS
from ma2t_pl.evaluation.attacks import ATTACKS
from ma2t_pl.evaluation.conditions import (
    CONDITIONS,
    CameraShuffle,
    evaluated_indices,
    grey_images,
)
from ma2t_pl.evaluation.corruptions import CORRUPTIONS, SEVERITIES, CorruptImages
from ma2t_pl.evaluation.objectives import (
    OBJECTIVES,
    ObjectiveName,
    plan_l2_per_sample,
    slice_batch,
)
from ma2t_pl.evaluation.sanity import (
    REFERENCE_LABEL,
    batch_checks,
    reference_check,
    reference_pgd,
    transfer_checks,
)
from ma2t_pl.evaluation.transfer import PerturbationStore, strongest
from ma2t_pl.evaluation.white_box import DEFAULT_RESTARTS
from ma2t_pl.injection import EndToEndModel, NoiseInjector
from ma2t_pl.metrics import build_metrics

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


def batch_seed(seed: int, batch: Mapping[str, Any], batch_idx: int) -> int:
    """The attack seed of a batch, fixed by its first sample (see the module docstring)."""
    if "scene_index" in batch and "frame_index" in batch:
        scene, frame = int(batch["scene_index"][0]), int(batch["frame_index"][0])
        return (seed * 1_000_003 + scene * 10_007 + frame) % (2**31)
    return (seed * 1_000_003 + batch_idx) % (2**31)


@dataclass
class Perturbed:
    """The inputs the model is evaluated on, and the attack's own damage values ``[B]``."""

    batch: dict[str, Any]
    noise: NoiseInjector | None = None
    damage: Tensor | None = None
    clean_damage: Tensor | None = None
    forwards: int = 0


def perturb(
    model: EndToEndModel,
    batch: Mapping[str, Any],
    spec: AttackSpec,
    settings: AttackSettings,
    seed: int,
    shuffle: CameraShuffle | None = None,
) -> Perturbed:
    """Apply ``spec`` to ``batch`` (image and adaptive attacks need autograd).

    ``camera_shuffle`` needs ``shuffle``, its mapping over the evaluated dataset.
    """
    batch = dict(batch)
    if spec.kind == "clean":
        return Perturbed(batch)
    if spec.kind == "input":
        if spec.name == "grey":
            return Perturbed(grey_images(batch))
        if shuffle is None:
            raise ValueError(
                "camera_shuffle needs its mapping over the evaluated val samples (a CameraShuffle)"
            )
        return Perturbed(shuffle(batch))
    if spec.kind == "corruption":
        return Perturbed(CorruptImages(spec.name, spec.severity, seed)(batch))
    if spec.kind == "transfer":
        if spec.store is None:
            raise ValueError(f"transfer attack {spec.label!r} has no perturbation folder")
        return Perturbed(PerturbationStore(spec.store).apply(batch))
    if spec.kind == "adaptive":
        options = {"steps": settings.steps, "restarts": settings.restarts}
        kwargs = {k: v for k, v in options.items() if v is not None}
        out = adaptive_attack(
            model, batch, spec.name, seed=seed, step_rule=settings.protocol, **kwargs
        )
        injector = NoiseInjector(set(out.noise), noise=out.noise, requires_grad=False)
        return Perturbed(batch, injector, out.damage, out.clean_damage)
    if spec.kind == "reference":
        out = reference_pgd(model, batch, objective=settings.objective, seed=seed)
    else:
        out = ATTACKS[spec.name](model, batch, **image_attack_kwargs(spec.name, settings, seed))
    return Perturbed(
        {**batch, "img": out.adv_img}, None, out.damage, out.clean_damage, out.forwards
    )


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


class AttackStats(Metric):
    """Sums of an attack's damage, the clean damage, and every sample's planning L2."""

    full_state_update = False

    def __init__(self) -> None:
        super().__init__()
        self.add_state("damage", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("clean_damage", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("attacked", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("samples", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("forwards", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("seconds", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("plan_l2", [], dist_reduce_fx="cat")

    def update(  # type: ignore[override]
        self, perturbed: Perturbed, plan_l2: Tensor, seconds: float
    ) -> None:
        if perturbed.damage is not None and perturbed.clean_damage is not None:
            self.damage += perturbed.damage.detach().double().sum()
            self.clean_damage += perturbed.clean_damage.detach().double().sum()
            self.attacked += perturbed.damage.numel()
        self.samples += plan_l2.numel()
        self.forwards += perturbed.forwards
        self.seconds += seconds
        self.plan_l2.append(plan_l2.detach().float())

    def compute(self) -> dict[str, Any]:
        plan = self.plan_l2
        if isinstance(plan, list):
            plan = torch.cat(plan) if plan else torch.zeros(0)
        attacked = float(self.attacked)
        return {
            "damage": float(self.damage) / attacked if attacked else None,
            "clean_damage": float(self.clean_damage) / attacked if attacked else None,
            "samples": int(self.samples),
            "forwards": int(self.forwards),
            "plan_l2_per_sample": [float(v) for v in plan.cpu()],
            "seconds": round(float(self.seconds), 3),
        }


class AttackedEvaluation(LightningModule):
    """Validation of ``model`` clean and under every attack in ``specs`` (see the module doc).

    With ``store_root`` the image attacks' perturbations are also stored for transfer, one
    folder per attack label (:class:`PerturbationStore`).
    """

    def __init__(
        self,
        model: EndToEndModel,
        specs: Sequence[AttackSpec],
        settings: AttackSettings,
        store_root: Path | None = None,
    ) -> None:
        super().__init__()
        self.model = model
        self.specs = list(specs)
        self.settings = settings
        self.store_root = store_root
        keys = [f"a{i}" for i in range(len(self.specs))]
        self.task_metrics = nn.ModuleDict({k: build_metrics(model) for k in keys})
        self.attack_stats = nn.ModuleDict({k: AttackStats() for k in keys})
        self.results: dict[str, dict[str, Any]] = {}
        self.shuffle: CameraShuffle | None = None

    def setup(self, stage: str) -> None:
        """Under DDP, fail on every rank if one rank has no val batches (module docstring)."""
        trainer = self.trainer
        if trainer.world_size < 2 or trainer.datamodule is None:
            return
        batches = len(trainer.datamodule.val_dataloader())
        local = torch.tensor(batches, device=trainer.strategy.root_device)
        counts = trainer.strategy.all_gather(local).flatten().tolist()
        empty = [rank for rank, n in enumerate(counts) if n == 0]
        if empty:
            raise ValueError(
                f"evaluation under DDP: rank(s) {empty} of {trainer.world_size} get no val "
                f"batches (val batches per rank: {counts}); each rank needs at least one whole "
                "val scene, so use fewer devices or more val scenes"
            )

    def on_validation_start(self) -> None:
        """``camera_shuffle``: draw its mapping over the samples this run evaluates."""
        self.shuffle = None
        if not any(s.kind == "input" and s.name == "camera_shuffle" for s in self.specs):
            return
        trainer = self.trainer
        loader = trainer.val_dataloaders
        if isinstance(loader, (list, tuple)):
            loader = loader[0]
        indices = evaluated_indices(loader, trainer.num_val_batches[0], trainer.world_size)
        self.shuffle = CameraShuffle(loader.dataset, indices, self.settings.seed)

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        seed = batch_seed(self.settings.seed, batch, batch_idx)
        for i, spec in enumerate(self.specs):
            start = time.perf_counter()
            perturbed = perturb(self.model, batch, spec, self.settings, seed, self.shuffle)
            if self.store_root is not None and spec.kind == "image":
                store = PerturbationStore(self.store_root / spec.label)
                store.save_batch(batch, perturbed.batch["img"])
            with torch.no_grad():
                out = self.model(perturbed.batch, noise=perturbed.noise)
            plan = plan_l2_per_sample(
                out.outputs["plan_traj"], batch["ego_fut_traj"], batch["ego_fut_mask"]
            )
            self.task_metrics[f"a{i}"].update(out.outputs, perturbed.batch)
            self.attack_stats[f"a{i}"].update(perturbed, plan, time.perf_counter() - start)

    def on_validation_epoch_end(self) -> None:
        self.results = {}
        for i, spec in enumerate(self.specs):
            metrics = {k: _number(v) for k, v in self.task_metrics[f"a{i}"].compute().items()}
            stats = self.attack_stats[f"a{i}"].compute()
            self.results[spec.label] = {
                "kind": spec.kind,
                "objective": attack_objective(spec, self.settings),
                "metrics": metrics,
                **stats,
            }
            self.task_metrics[f"a{i}"].reset()
            self.attack_stats[f"a{i}"].reset()


def attack_objective(spec: AttackSpec, settings: AttackSettings) -> str | None:
    """The objective an attack maximises (its ``damage``); None for inputs it does not attack."""
    if spec.kind in ("image", "reference"):
        return {"apgd_total": "total", "apgd_plan": "plan"}.get(spec.name, settings.objective)
    if spec.kind == "adaptive":
        return "plan" if ADAPTIVE_ATTACKS[spec.name] == "plan" else "total"
    return None


def _number(value: Any) -> float | None:
    value = float(value)
    return None if math.isnan(value) else value


@dataclass
class EvaluationRun:
    """How to run the loop: batches, devices and the progress bar."""

    limit_batches: int | float = 1.0
    accelerator: str = "auto"
    devices: int | str = 1
    progress: bool = True
    trainer_kwargs: dict[str, Any] = field(default_factory=dict)

    def trainer(self) -> Trainer:
        return Trainer(
            accelerator=self.accelerator,
            devices=self.devices,
            inference_mode=False,  # the attacks need autograd inside the validation loop
            logger=False,
            enable_checkpointing=False,
            enable_model_summary=False,
            enable_progress_bar=self.progress,
            limit_val_batches=self.limit_batches,
            **self.trainer_kwargs,
        )


def evaluate_model(
    model: EndToEndModel,
    datamodule: Any,
    specs: Sequence[AttackSpec],
    settings: AttackSettings = AttackSettings(),  # noqa: B008 (frozen dataclass)
    run: EvaluationRun | None = None,
    store_root: Path | None = None,
) -> dict[str, dict[str, Any]]:
    """Results per attack label: ``metrics`` (every task metric), damage, seconds, samples."""
    run = run or EvaluationRun()
    trainer = run.trainer()
    full = isinstance(run.limit_batches, float) and run.limit_batches == 1.0
    if trainer.world_size > 1 and not full:
        raise ValueError(
            f"limit_batches={run.limit_batches!r} with {trainer.world_size} processes: Lightning "
            "limits each rank's batches, so the run would judge other samples than one process "
            "does; evaluate all batches (1.0) under DDP, or limit batches with devices=1"
        )
    module = AttackedEvaluation(model, specs, settings, store_root)
    trainer.validate(module, datamodule=datamodule, verbose=False)
    return module.results


# ------------------------------------------------------------------------------ checkpoints
def import_class(class_path: str) -> type:
    module_name, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError, ValueError) as err:
        raise ValueError(f"model class {class_path!r} cannot be imported ({err})") from err
    if not (isinstance(cls, type) and issubclass(cls, EndToEndModel)):
        raise ValueError(f"model class {class_path!r} is not an ma2t_pl EndToEndModel")
    return cls


def load_model(
    checkpoint: Path, class_path: str | None = None, init_args: Mapping[str, Any] | None = None
) -> EndToEndModel:
    """The model of a :class:`DrivingModule` checkpoint, in eval mode.

    ``class_path`` (with ``init_args``) builds it as a config's ``model.model`` section does;
    without it the class recorded in the checkpoint is built with its default arguments.
    """
    checkpoint = Path(checkpoint)
    if class_path is None:
        class_path = load_checkpoint(checkpoint).get(MODEL_CLASS_KEY)
        if class_path is None:
            raise ValueError(
                f"checkpoint {checkpoint} records no model class ({MODEL_CLASS_KEY!r}): "
                "give --config or --model"
            )
    model = import_class(class_path)(**dict(init_args or {}))
    load_model_weights(model, checkpoint)
    return model.eval()


def run_name(checkpoint: Path) -> str:
    """``runs/<name>/checkpoints/last.ckpt`` -> ``<name>``; otherwise the file's stem."""
    checkpoint = Path(checkpoint)
    if checkpoint.parent.name == "checkpoints" and checkpoint.parent.parent.name:
        return checkpoint.parent.parent.name
    return checkpoint.stem


def unique_names(checkpoints: Sequence[Path]) -> list[str]:
    """Run names, with ``-2``, ``-3``... where two checkpoints share one."""
    names: list[str] = []
    for ckpt in checkpoints:
        name, k = run_name(ckpt), 2
        while name in names:
            name, k = f"{run_name(ckpt)}-{k}", k + 1
        names.append(name)
    return names


# ------------------------------------------------------------------------------ whole runs
def evaluate(
    checkpoints: Mapping[str, Path],
    datamodule: Any,
    specs: Sequence[AttackSpec],
    settings: AttackSettings = AttackSettings(),  # noqa: B008 (frozen dataclass)
    run: EvaluationRun | None = None,
    *,
    class_path: str | None = None,
    init_args: Mapping[str, Any] | None = None,
    transfer_from: Mapping[str, Path] | None = None,
    sanity: bool = False,
    work_dir: Path | None = None,
    figure: Path | None = None,
) -> dict[str, Any]:
    """Every checkpoint under every attack, optional black-box transfer and sanity checks.

    Returns the results document (``settings``, ``models``, ``sources``, ``sanity``) that
    ``ma2t evaluate`` writes as ``results.json``; under DDP every rank returns the same numbers.
    Transfer sources are built from the class their checkpoint records (the config's
    ``init_args`` apply when it is the configured class); their image attacks' perturbations are
    stored under ``work_dir/transfer/<source>/<attack>``. ``figure`` names a PNG of the first val
    sample (:func:`sample_figure`), drawn by rank 0 only.
    """
    run = run or EvaluationRun()
    results: dict[str, Any] = {
        "settings": {
            "attacks": [s.label for s in specs],
            "steps": settings.steps,
            "restarts": settings.restarts,
            "square_queries": settings.square_queries,
            "objective": settings.objective,
            "seed": settings.seed,
            "limit_batches": run.limit_batches,
            **settings.describe(),
        },
        "models": {},
        "sources": {},
        "sanity": None,
    }
    evaluated = list(specs)
    if sanity and not any(s.kind == "reference" for s in evaluated):
        evaluated.append(AttackSpec(REFERENCE_LABEL, "reference", REFERENCE_LABEL))
    models: dict[str, EndToEndModel] = {}
    for name, ckpt in checkpoints.items():
        model = load_model(ckpt, class_path, init_args)
        models[name] = model
        results["models"][name] = {
            "checkpoint": str(ckpt),
            "model_class": _class_path(model),
            "attacks": evaluate_model(model, datamodule, evaluated, settings, run),
            "transfer": {},
        }
    if transfer_from:
        _transfer(results, models, datamodule, specs, settings, run, transfer_from, work_dir,
                  class_path, init_args)  # fmt: skip
    if sanity:
        results["sanity"] = [c.as_dict() for c in _sanity(results, models, datamodule, settings)]
        for check in results["sanity"]:
            if not check["passed"]:
                warnings.warn(
                    f"SANITY CHECK FAILED: {check['name']}: {check['detail']}",
                    RuntimeWarning,
                    stacklevel=2,
                )
    if figure is not None:
        results["figure"] = str(figure)
        if rank_zero_only.rank == 0:  # one writer under DDP, and rank 0 holds the first sample
            sample_figure(figure, models, datamodule, specs, settings)
    return results


def _class_path(model: EndToEndModel) -> str:
    return f"{type(model).__module__}.{type(model).__qualname__}"


def _transfer(
    results: dict[str, Any],
    models: Mapping[str, EndToEndModel],
    datamodule: Any,
    specs: Sequence[AttackSpec],
    settings: AttackSettings,
    run: EvaluationRun,
    sources: Mapping[str, Path],
    work_dir: Path | None,
    class_path: str | None,
    init_args: Mapping[str, Any] | None,
) -> None:
    image_specs = [s for s in specs if s.kind == "image"]
    if not image_specs:
        raise ValueError("--transfer-from needs at least one image attack in --attacks")
    if work_dir is None:
        raise ValueError("transfer attacks need a work_dir to store their perturbations in")
    configured = import_class(class_path) if class_path else None
    for source, ckpt in sources.items():
        recorded = load_checkpoint(Path(ckpt)).get(MODEL_CLASS_KEY)
        same = configured is not None and recorded and import_class(recorded) is configured
        model = load_model(ckpt, recorded, init_args if same else None)
        root = Path(work_dir) / "transfer" / source
        own, transferred = transfer_attacks(
            model, models, datamodule, image_specs, settings, run, root
        )
        results["sources"][source] = {
            "checkpoint": str(ckpt),
            "model_class": _class_path(model),
            "attacks": own,
        }
        for target, entry in transferred.items():
            results["models"][target]["transfer"][source] = entry


def transfer_attacks(
    source: EndToEndModel,
    targets: Mapping[str, EndToEndModel],
    datamodule: Any,
    image_specs: Sequence[AttackSpec],
    settings: AttackSettings,
    run: EvaluationRun,
    root: Path,
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """Black box: the image attacks run on ``source`` and stored under ``root``, then applied to
    every target. Returns the source's own results and, per target, ``{"attacks",
    "strongest"}`` (the transferred attack that did the most damage)."""
    own = evaluate_model(source, datamodule, image_specs, settings, run, root)
    stored = [AttackSpec(s.label, "transfer", s.label, store=root / s.label) for s in image_specs]
    transferred = {}
    for name, model in targets.items():
        attacks = evaluate_model(model, datamodule, stored, settings, run)
        transferred[name] = {"attacks": attacks, "strongest": strongest(attacks)}
    return own, transferred


def _sanity(
    results: Mapping[str, Any],
    models: Mapping[str, EndToEndModel],
    datamodule: Any,
    settings: AttackSettings,
) -> list[Any]:
    """The batch checks on the first model and val batch, and the transfer checks."""
    checks = []
    if models:
        model = next(iter(models.values()))
        checks += batch_checks(
            model,
            first_batch(datamodule, model),
            pgd=functools.partial(ATTACKS["pgd_linf"], step_rule=settings.protocol),
            steps=settings.pgd_steps,
            restarts=settings.restarts or 1,
            objective=settings.objective,
            seed=settings.seed,
        )
    checks += reference_check(results["models"])
    checks += transfer_checks(results["models"])
    return checks


def first_batch(datamodule: Any, model: EndToEndModel) -> dict[str, Any]:
    """The first val batch on the model's device."""
    device = next(model.parameters()).device
    batch = next(iter(datamodule.val_dataloader()))
    return {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}


def sample_figure(
    path: Path,
    models: Mapping[str, EndToEndModel],
    datamodule: Any,
    specs: Sequence[AttackSpec],
    settings: AttackSettings = AttackSettings(),  # noqa: B008 (frozen dataclass)
) -> Path:
    """The first val sample: the first model clean and attacked, every other model attacked
    ("defended"), under the first attack of ``specs`` that is not ``clean`` or an input condition."""
    from ma2t_pl.evaluation.report import SamplePanel, draw_sample

    attack = next((s for s in specs if s.kind not in ("clean", "input", "transfer")), None)
    if attack is None:
        raise ValueError("the sample figure needs an attack besides 'clean'")
    names = list(models)
    full = first_batch(datamodule, models[names[0]])
    batch = slice_batch(full, 0, int(full["img"].shape[0]))
    panels = []
    for k, name in enumerate(names):
        model = models[name]
        for spec in [AttackSpec("clean", "clean"), attack] if k == 0 else [attack]:
            perturbed = perturb(model, batch, spec, settings, batch_seed(settings.seed, batch, 0))
            with torch.no_grad():
                out = model(perturbed.batch, noise=perturbed.noise)
            role = "clean" if spec.kind == "clean" else ("attacked" if k == 0 else "defended")
            title = f"{name} {role}" + ("" if spec.kind == "clean" else f" ({spec.label})")
            panels.append(SamplePanel(title, perturbed.batch["img"][0], out.outputs))
    return draw_sample(Path(path), batch, panels)
