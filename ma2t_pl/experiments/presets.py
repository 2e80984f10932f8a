"""How big an experiment is: data, schedules, attack strength and seeds, by preset name.

``tiny`` exists for the smoke test: a generated 3-scene dataroot of 8 samples each (so the val
scene has samples with a 3 s future), tiny models, two batches per epoch. ``small`` is the
UniAD-mini main table in about an hour on 2 CPU cores: default data, fine-tunes on a part of
each epoch, validation and evaluation on every fifth sample of each val scene (all scenes and
their scenarios, not the first batches' one scene) with one restart. ``paper`` is the paper's
protocol at our scale: both models, three seeds, whole epochs, the whole val split, five
restarts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from datamodules.spec import SYNTHETIC_VAL_SCENES


@dataclass(frozen=True)
class Schedule:
    """Epochs and the train batches per epoch (Lightning's ``limit_train_batches``)."""

    epochs: int
    train_batches: int | float = 1.0


@dataclass(frozen=True)
class GeneratedData:
    """A synthetic dataroot the experiment writes itself (instead of the default one)."""

    scenes: int
    samples_per_scene: int
    image_size: tuple[int, int]
    seed: int = 0
    version: str = "v1.0-mini"


@dataclass(frozen=True)
class Preset:
    """Everything an experiment command needs to know besides which experiment it is."""

    name: str
    models: tuple[str, ...]
    seeds: tuple[int, ...]
    vanilla: Schedule
    finetune: Schedule
    quick_vanilla: Schedule
    quick_finetune: Schedule
    val_scenes: int = SYNTHETIC_VAL_SCENES
    val_stride: int = 1  # every k-th sample of each val scene, in validation and evaluation
    batch_size: int = 4
    num_workers: int = 2
    generated: GeneratedData | None = None
    train_val_batches: int | float = 1.0
    eval_batches: int | float = 1.0
    attack_steps: int | None = None
    attack_restarts: int | None = None
    square_queries: int | None = None
    dwaa_interval: int = 100
    max_epochs: int = 5
    budget_factors: tuple[float, ...] = (0.5, 2.0, 4.0)
    corruption_severities: str = "1-5"
    transfer_other_architecture: bool = True
    model_args: dict[str, dict[str, Any]] = field(default_factory=dict)

    def data_section(self, data_root: str | None, cache_dir: str | None) -> dict[str, Any]:
        """The ``data`` section of every config of this preset."""
        data: dict[str, Any] = {
            "dataroot": data_root,
            "cache_dir": cache_dir,
            "version": self.generated.version if self.generated else "v1.0-trainval",
            "batch_size": self.batch_size,
            "num_workers": self.num_workers,
            "val_scenes": self.val_scenes,
            "val_stride": self.val_stride,
        }
        if self.generated is not None:
            data["image_size"] = list(self.generated.image_size)
        return data


TINY_MODEL = {"dim": 8, "bev_size": [8, 8], "num_queries": 8, "num_map_queries": 4, "modes": 2}

PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny",
        models=("uniad_mini",),  # VAD-mini still trains, as the cross-architecture source
        seeds=(0,),
        vanilla=Schedule(1, 2),
        finetune=Schedule(1, 2),
        quick_vanilla=Schedule(1, 2),
        quick_finetune=Schedule(1, 2),
        val_scenes=1,
        batch_size=2,
        num_workers=0,
        generated=GeneratedData(scenes=3, samples_per_scene=8, image_size=(64, 36), seed=3),
        train_val_batches=1,
        eval_batches=1,
        attack_steps=3,  # a step or two from a random start need not climb above the clean loss
        attack_restarts=1,
        square_queries=2,
        dwaa_interval=1,
        max_epochs=2,
        budget_factors=(),
        corruption_severities="3",
        model_args={"uniad_mini": TINY_MODEL, "vad_mini": TINY_MODEL},
    ),
    "small": Preset(
        name="small",
        models=("uniad_mini",),
        seeds=(0,),
        vanilla=Schedule(4),
        finetune=Schedule(3, 60),
        quick_vanilla=Schedule(5, 100),
        quick_finetune=Schedule(1, 80),
        val_stride=5,  # 160 samples spread over all 40 val scenes and their scenarios
        train_val_batches=1.0,
        eval_batches=1.0,
        attack_restarts=1,
        square_queries=20,
        dwaa_interval=20,
        corruption_severities="1-5",
    ),
    "paper": Preset(
        name="paper",
        models=("uniad_mini", "vad_mini"),
        seeds=(0, 1, 2),
        vanilla=Schedule(4),
        finetune=Schedule(1),
        quick_vanilla=Schedule(10),
        quick_finetune=Schedule(3),
        dwaa_interval=100,
    ),
}


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"--preset must be one of {', '.join(PRESETS)}, got {name!r}")
    return PRESETS[name]
