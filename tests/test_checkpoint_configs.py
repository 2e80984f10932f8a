"""Every training config keeps the best checkpoint *and* the latest one as ``last.ckpt``.

Since Lightning 2.6, ``ModelCheckpoint(save_last=True)`` next to a monitored top-k writes
``last.ckpt`` only when a new best is saved, so ``last.ckpt`` silently became the best epoch
(selected on the validation split) instead of the latest. Fine-tuning, evaluation and resuming
all read ``last.ckpt`` as "where training ended", so each config carries a second, unmonitored
``ModelCheckpoint(filename="last")`` that overwrites it after every epoch.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import pytest
import torch
import yaml
from lightning.pytorch.callbacks import ModelCheckpoint

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))
TRAINING_CONFIGS = [p for p in CONFIGS if "callbacks" in yaml.safe_load(p.read_text())["trainer"]]


def checkpoint_callbacks(path: Path) -> list[dict[str, Any]]:
    callbacks = yaml.safe_load(path.read_text())["trainer"]["callbacks"]
    return [c["init_args"] for c in callbacks if c["class_path"].endswith("ModelCheckpoint")]


@pytest.mark.parametrize("path", TRAINING_CONFIGS, ids=lambda p: p.stem)
def test_config_keeps_the_best_and_the_latest_epoch(path: Path):
    best, last = checkpoint_callbacks(path)
    assert best["monitor"] == "val/plan_l2_at_avg" and not best.get("save_last")
    assert last["monitor"] is None and last["filename"] == "last" and last["save_top_k"] == 1
    assert last["enable_version_counter"] is False  # a resumed run overwrites, no last-v1
    assert last["dirpath"] == best["dirpath"]


class GettingWorse(pl.LightningModule):
    """Its validation planning L2 rises every epoch: the best epoch is the first."""

    def __init__(self) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        return self.layer(batch[0]).pow(2).mean()

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        self.log("val/plan_l2_at_avg", float(self.current_epoch + 1))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.1)


def test_last_ckpt_is_the_final_epoch_even_when_it_is_not_the_best(tmp_path: Path):
    callbacks = []
    for args in checkpoint_callbacks(CONFIGS[0].with_name("vanilla_uniad_mini.yaml")):
        callbacks.append(ModelCheckpoint(**{**args, "dirpath": str(tmp_path)}))
    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.randn(4, 2)), 2)
    trainer = pl.Trainer(
        max_epochs=3, callbacks=callbacks, logger=False, enable_progress_bar=False,
        enable_model_summary=False, accelerator="cpu",
    )  # fmt: skip
    trainer.fit(GettingWorse(), data, data)
    last = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert last["global_step"] == trainer.global_step == 6
    assert (tmp_path / "best-epoch=00.ckpt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best-epoch=00.ckpt", "last.ckpt"]
