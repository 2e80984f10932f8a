"""The evaluation loop as a LightningModule: clean and attacked task metrics for every attack.

:class:`AttackedEvaluation` is run by ``Trainer(inference_mode=False).validate`` on the
datamodule's val scenes (in scene order). Each validation step perturbs the batch once per
attack (:func:`~ma2t_pl.evaluation.perturb.perturb`), runs the model on the perturbed inputs
under ``no_grad`` and updates that attack's own fresh metric collection. Lightning gives the
progress bar and ``limit_val_batches``. Under DDP the datamodule gives each rank whole scenes
(none repeated) and every number (task metrics, attack damage, sample counts, per-sample
planning L2, seconds summed over ranks) comes from torchmetrics states reduced at ``compute``;
both paths are tested (``tests/evaluation/test_evaluate_ddp.py`` runs
``tests/harness/evaluate_ddp_check.py``, which requires identical numbers with 1 and 2
processes). They match exactly when the batches match, i.e. when every val scene's length is a
multiple of the batch size (a single-process batch can otherwise straddle two scenes, which
changes that batch's attack seed and random start). A rank without val batches is refused on
every rank alike (Lightning skips the loop there and the other ranks would wait forever in the
reduction). Attack damage (the objective each attack maximises) and the per-sample planning L2
of the final forward are kept next to the task metrics.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch import LightningModule
from torch import nn

from ma2t_pl.evaluation.attack_stats import AttackStats
from ma2t_pl.evaluation.conditions import CameraShuffle, evaluated_indices
from ma2t_pl.evaluation.objectives import plan_l2_per_sample
from ma2t_pl.evaluation.perturb import batch_seed, perturb
from ma2t_pl.evaluation.specs import AttackSettings, AttackSpec, attack_objective
from ma2t_pl.evaluation.transfer import PerturbationStore
from ma2t_pl.injection import EndToEndModel
from ma2t_pl.metrics import build_metrics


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


def _number(value: Any) -> float | None:
    value = float(value)
    return None if math.isnan(value) else value
