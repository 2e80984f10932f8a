"""The Lightning wrapper: clean or adversarial training of any :class:`EndToEndModel`.

``training_step`` is the min-max of adversarial training (:func:`ma2t_pl.training_step.
step_losses`): an inner maximisation over the noise at the model's injection points
(``ma2t_pl.adversary``, gradients w.r.t. the noise only), then the outer loss ``sum_j W_j L_j``
on the adversarial forward, optionally mixed with the clean loss. With no adversary it is
vanilla training. The per-module weights ``W_j`` live in
``loss_weights`` and are adapted by the DWAA callback (``callbacks.dwaa``); they are a plain
attribute, never a buffer, because DDP broadcasts buffers from rank 0 at every forward.

Schedules (``AdversaryConfig.schedule``, docs/schedules.md): ``warm_start`` keeps its
per-sample noise store here (same on every rank, in the checkpoint); ``free`` asks the
datamodule to replay every batch (``setup``), steps its carried noise in ``on_after_backward``
and checkpoints every rank's carried noise.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from lightning.pytorch import LightningModule
from torch import Tensor

from ma2t_pl import checkpoint_io
from ma2t_pl.adversary import AdversaryConfig
from ma2t_pl.adversary.free import FreeNoise
from ma2t_pl.adversary.objectives import weighted_total
from ma2t_pl.adversary.warm_start import WarmStartStore
from ma2t_pl.checkpoints import (
    MODEL_CLASS_KEY,
    MODEL_INIT_KEY,
    class_path,
    load_model_weights,
    recorded_init_args,
)
from ma2t_pl.injection import EndToEndModel
from ma2t_pl.metrics import build_metrics
from ma2t_pl.randomness import mix_seed
from ma2t_pl.resume import DeferredSignal, normalise
from ma2t_pl.training_step import step_losses

WARM_START_KEY = "ma2t_warm_start"
"""Checkpoint key of the warm-start schedule's per-sample noise."""
FREE_KEY = "ma2t_free_noise"
"""Checkpoint key of the free schedule's carried noise, one entry per rank."""


class DrivingModule(LightningModule):
    """Trains and evaluates one end-to-end driving model.

    Args:
        model: the pure-torch model (UniAD-mini, VAD-mini or a user's own ``EndToEndModel``).
        adversary: inner-maximisation settings; ``None`` trains on clean inputs only.
        clean_loss_weight: share of the clean loss in the outer objective,
            ``(1 - c) * L_adv + c * L_clean`` (FGSM-AT uses 0.5); 0 = adversarial loss only.
        lr, weight_decay, warmup_steps: AdamW with linear warm-up and cosine decay per step.
        init_checkpoint: weights to start from (the default MA2T path fine-tunes a vanilla
            checkpoint); loaded with ``torch.load(weights_only=True)``.
        freeze: module prefixes (e.g. ``["track"]``) whose parameters are not trained.
    """

    def __init__(
        self,
        model: EndToEndModel,
        adversary: AdversaryConfig | None = None,
        clean_loss_weight: float = 0.0,
        lr: float = 2e-3,
        weight_decay: float = 1e-2,
        warmup_steps: int = 50,
        init_checkpoint: str | None = None,
        freeze: Sequence[str] = (),
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["model"])
        if not isinstance(model, EndToEndModel):
            raise TypeError(
                f"model must be an ma2t_pl.injection.EndToEndModel, got {type(model).__name__}"
            )
        if not 0.0 <= clean_loss_weight <= 1.0:
            raise ValueError(f"clean_loss_weight must be in [0, 1], got {clean_loss_weight}")
        if lr <= 0:
            raise ValueError(f"lr must be positive, got {lr}")
        self.model = model
        self.adversary = adversary
        if adversary is not None:
            adversary.validate_for(model)
        self.clean_loss_weight = clean_loss_weight
        self.module_names: tuple[str, ...] = tuple(model.module_names)
        self.loss_weights: dict[str, float] = {name: 1.0 for name in self.module_names}
        self.skipped_steps = 0
        self.warm_start: WarmStartStore | None = None
        if adversary is not None and adversary.schedule == "warm_start":
            self.warm_start = WarmStartStore.for_config(adversary)
        self.free: FreeNoise | None = None
        if adversary is not None and adversary.schedule == "free":
            self.free = FreeNoise(adversary, model)
        self._requeue_signal = DeferredSignal()
        if init_checkpoint is not None:
            load_model_weights(self.model, Path(init_checkpoint))
        self._freeze(freeze)
        self.val_metrics = build_metrics(model, prefix="val/")
        self.test_metrics = build_metrics(model, prefix="test/")

    # ----------------------------------------------------------------------------- training
    def weighted_loss(self, losses: Mapping[str, Tensor]) -> Tensor:
        return weighted_total(losses, self.loss_weights)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> dict[str, Any] | None:
        seed = self._attack_seed() if self.adversary is not None else None
        step = step_losses(
            self.model, batch, self.loss_weights, self.adversary, self.clean_loss_weight, seed,
            store=self.warm_start, exchange=self._exchange(), free=self.free,
        )  # fmt: skip
        total, losses, clean_losses = step.total, step.losses, step.clean_losses

        if not self._all_ranks_finite(total):
            self.skipped_steps += 1
            warnings.warn(
                f"non-finite training loss at global step {self.global_step} "
                f"(module losses: { {k: float(v) for k, v in losses.items()} }); step skipped "
                f"({self.skipped_steps} skipped so far)",
                RuntimeWarning,
                stacklevel=2,
            )
            self.log("train/skipped_steps", float(self.skipped_steps))
            return None

        bsz = batch["img"].shape[0]
        self.log("train/loss", total, prog_bar=True, batch_size=bsz)
        self.log_dict({f"train/loss_{k}": v.detach() for k, v in losses.items()}, batch_size=bsz)
        if clean_losses is not None:
            self.log_dict(
                {f"train/clean_loss_{k}": v.detach() for k, v in clean_losses.items()},
                batch_size=bsz,
            )
        return {"loss": total, "module_losses": {k: v.detach() for k, v in losses.items()}}

    def _attack_seed(self) -> int:
        """The random start of step t on rank k depends only on (seed, t, k): a resumed run draws
        the same noise as an uninterrupted one, although the global RNG is not checkpointed."""
        base = int(os.environ.get("PL_GLOBAL_SEED", 0))
        rank = self.global_rank if self._trainer is not None else 0
        return mix_seed(base, self.global_step, rank, outer_factor=1_009, bits=63)

    def on_after_backward(self) -> None:
        # free training: the backward that made the parameter gradients also made the noise's
        if self.free is not None:
            self.free.ascend()

    def _exchange(self) -> Any:
        """Gathers an object from every rank in rank order under DDP (None: one process)."""
        if self._trainer is None or self.trainer.world_size == 1 or not dist.is_initialized():
            return None

        def exchange(obj: Any) -> list[Any]:
            gathered: list[Any] = [None] * dist.get_world_size()
            dist.all_gather_object(gathered, obj)
            return gathered

        return exchange

    def _all_ranks_finite(self, loss: Tensor) -> bool:
        bad = torch.tensor(0.0 if torch.isfinite(loss) else 1.0, device=loss.device)
        if self.trainer is not None and self.trainer.world_size > 1:
            bad = self.trainer.strategy.reduce(bad, reduce_op="sum")
        return bool(bad.item() == 0)

    # ---------------------------------------------------------------------------- evaluation
    def _eval_step(self, batch: dict[str, Any], stage: str) -> None:
        out = self.model(batch)
        bsz = batch["img"].shape[0]
        self.log_dict(
            {f"{stage}/loss_{k}": v for k, v in out.losses.items()},
            batch_size=bsz,
            sync_dist=True,
        )
        self.log(f"{stage}/loss", self.weighted_loss(out.losses), batch_size=bsz, sync_dist=True)
        metrics = self.val_metrics if stage == "val" else self.test_metrics
        metrics.update(out.outputs, batch)

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def on_validation_epoch_end(self) -> None:
        self._log_metrics(self.val_metrics)

    def on_test_epoch_end(self) -> None:
        self._log_metrics(self.test_metrics)

    def _log_metrics(self, metrics: Any) -> None:
        # each metric is reduced across ranks by torchmetrics in compute(); no further sync
        self.log_dict({k: float(v) for k, v in metrics.compute().items()}, sync_dist=False)
        metrics.reset()

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> dict[str, Any]:
        return self.model(batch).outputs

    # ----------------------------------------------------------------------------- optimiser
    def configure_optimizers(self) -> dict[str, Any]:
        params = [p for p in self.model.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(
            params, lr=self.hparams.lr, weight_decay=self.hparams.weight_decay
        )
        total = max(1, int(self.trainer.estimated_stepping_batches))
        warmup = min(self.hparams.warmup_steps, total // 4)

        def schedule(step: int) -> float:
            if step < warmup:
                return (step + 1) / (warmup + 1)
            progress = (step - warmup) / max(1, total - warmup)
            return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step"},
        }

    def setup(self, stage: str) -> None:
        # before Lightning reads or writes any checkpoint: atomic writes, one-line read errors
        checkpoint_io.install(self.trainer)
        if self.free is not None and stage == "fit":
            self._replay_batches(self.adversary.replays)

    def _replay_batches(self, replays: int) -> None:
        """Free training: the train loader yields each batch ``replays`` times (asked of the
        datamodule before Lightning builds the loader; see ma2t_pl.adversary.free)."""
        datamodule = self.trainer.datamodule
        if datamodule is None or not hasattr(datamodule, "batch_replays"):
            raise ValueError(
                "AdversaryConfig.schedule='free' replays every batch in the train loader: it "
                "needs a datamodule with a batch_replays attribute (NuScenesDataModule has "
                f"one), got {type(datamodule).__name__}"
            )
        datamodule.batch_replays = replays

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[MODEL_CLASS_KEY] = class_path(self.model)
        checkpoint[MODEL_INIT_KEY] = recorded_init_args(self.model)
        if self.warm_start is not None:
            checkpoint[WARM_START_KEY] = self.warm_start.state_dict()
        if self.free is not None:
            # rank 0 writes the file: it holds every rank's carried noise, in rank order
            exchange = self._exchange()
            mine = self.free.state_dict()
            checkpoint[FREE_KEY] = [mine] if exchange is None else exchange(mine)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        saved = checkpoint.get(MODEL_CLASS_KEY)
        if saved is not None and saved != class_path(self.model):
            raise ValueError(
                f"checkpoint holds a {saved}, but the configured model is a "
                f"{class_path(self.model)}: choose a checkpoint of the same architecture"
            )
        if self.warm_start is not None and WARM_START_KEY in checkpoint:
            self.warm_start.load_state_dict(checkpoint[WARM_START_KEY])
        if self.free is not None and FREE_KEY in checkpoint:
            ranks = checkpoint[FREE_KEY]
            rank = self.global_rank if self._trainer is not None else 0
            if rank < len(ranks):  # a rank the saving run did not have restarts from zero
                self.free.load_state_dict(ranks[rank], self.device)
        # Lightning reads the loop state after this hook: an end-of-epoch checkpoint resumes
        # at the next epoch's start (ma2t_pl.resume).
        normalise(checkpoint)

    # ------------------------------------------------- exact hpc checkpoints (ma2t_pl.resume)
    def on_train_start(self) -> None:
        self._requeue_signal.install(self.trainer)

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        self._requeue_signal.at_safe_point(self.trainer)

    def on_validation_end(self) -> None:
        if not self.trainer.sanity_checking:
            self._requeue_signal.at_safe_point(self.trainer)

    def on_train_epoch_end(self) -> None:
        self._requeue_signal.at_safe_point(self.trainer)

    def on_train_end(self) -> None:
        self._requeue_signal.at_safe_point(self.trainer)
        self._requeue_signal.uninstall()

    def teardown(self, stage: str) -> None:
        self._requeue_signal.uninstall()

    def _freeze(self, prefixes: Sequence[str]) -> None:
        names = [n for n, _ in self.model.named_parameters()]
        for prefix in prefixes:
            matched = [n for n in names if n == prefix or n.startswith(prefix + ".")]
            if not matched:
                tops = sorted({n.split(".")[0] for n in names})
                raise ValueError(
                    f"freeze: no parameters under {prefix!r} in {type(self.model).__name__}; "
                    f"top-level modules are {tops}"
                )
            for name, param in self.model.named_parameters():
                if name in matched:
                    param.requires_grad_(False)
