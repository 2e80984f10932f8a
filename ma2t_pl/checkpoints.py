"""Loading checkpoints safely: ``weights_only=True`` everywhere, and a clear architecture check.

A Lightning checkpoint of :class:`~ma2t_pl.lightning_module.DrivingModule` stores the model's
class path under ``MODEL_CLASS_KEY`` and its weights under ``state_dict`` with the ``model.``
prefix. Nothing in it is a pickled object, so it loads without executing code.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

MODEL_CLASS_KEY = "ma2t_model_class"
_PREFIX = "model."


def class_path(obj: object) -> str:
    cls = type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint file with ``weights_only=True``; errors name the file."""

    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for corrupt or unsafe files
        raise ValueError(
            f"checkpoint {path} cannot be loaded with weights_only=True ({err})"
        ) from err


def load_model_weights(model: nn.Module, path: Path) -> None:
    """Copy a checkpoint's model weights into ``model``, refusing another architecture."""

    ckpt = load_checkpoint(path)
    saved_class = ckpt.get(MODEL_CLASS_KEY)
    if saved_class is not None and saved_class != class_path(model):
        raise ValueError(
            f"checkpoint {path} holds a {saved_class}, but the configured model is a "
            f"{class_path(model)}: choose a checkpoint of the same architecture"
        )
    state = ckpt.get("state_dict", ckpt)
    weights = {k[len(_PREFIX) :]: v for k, v in state.items() if k.startswith(_PREFIX)}
    if not weights:
        raise ValueError(f"checkpoint {path} has no '{_PREFIX}*' weights in its state_dict")
    own = model.state_dict()
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    wrong_shape = sorted(k for k in set(own) & set(weights) if own[k].shape != weights[k].shape)
    if missing or unexpected or wrong_shape:
        raise ValueError(
            f"checkpoint {path} does not fit {class_path(model)}: "
            f"missing {missing[:5]}, unexpected {unexpected[:5]}, "
            f"other shapes {wrong_shape[:5]} (another architecture or model size?)"
        )
    model.load_state_dict(weights)
