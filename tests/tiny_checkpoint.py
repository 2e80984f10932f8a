"""A tiny UniAD-mini checkpoint (random weights, seed 0) and its config, for command tests."""

from __future__ import annotations

from pathlib import Path

import torch
import yaml

from ma2t_pl.checkpoints import MODEL_CLASS_KEY, class_path
from ma2t_pl.models import UniADMini

TINY = {"dim": 16, "bev_size": [8, 8], "num_queries": 8, "num_map_queries": 4}


def tiny_model(history: int = 0) -> UniADMini:
    torch.manual_seed(0)
    return UniADMini(**TINY, history=history)


def write_tiny_checkpoint(
    folder: Path, image_size: tuple[int, int] | None = None
) -> tuple[Path, Path]:
    """``(tiny.ckpt, tiny.yaml)`` in ``folder``; the YAML's ``data.image_size`` if given."""
    folder.mkdir(parents=True, exist_ok=True)
    model = tiny_model()
    ckpt = folder / "tiny.ckpt"
    state = {f"model.{k}": v for k, v in model.state_dict().items()}
    torch.save({"state_dict": state, MODEL_CLASS_KEY: class_path(model)}, ckpt)
    config: dict = {"model": {"model": {"class_path": class_path(model), "init_args": TINY}}}
    if image_size is not None:
        config["data"] = {"image_size": list(image_size)}
    path = folder / "tiny.yaml"
    path.write_text(yaml.safe_dump(config))
    return ckpt, path
