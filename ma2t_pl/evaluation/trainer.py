"""The Trainer an evaluation runs in: batches, devices, the progress bar, autograd on.

The attacks need autograd inside the validation loop, so the Trainer runs with
``inference_mode=False``. Under DDP ``limit_batches`` is refused: Lightning counts it per rank,
so it would judge other samples than a single process.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lightning.pytorch import Trainer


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

    def check_world_size(self, world_size: int) -> None:
        """Refuse a batch limit under DDP (module docstring)."""
        full = isinstance(self.limit_batches, float) and self.limit_batches == 1.0
        if world_size > 1 and not full:
            raise ValueError(
                f"limit_batches={self.limit_batches!r} with {world_size} processes: Lightning "
                "limits each rank's batches, so the run would judge other samples than one "
                "process does; evaluate all batches (1.0) under DDP, or limit batches with "
                "devices=1"
            )
