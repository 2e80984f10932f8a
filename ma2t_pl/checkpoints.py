"""Loading checkpoints safely: ``weights_only=True`` everywhere, and a clear architecture check.

A Lightning checkpoint of :class:`~ma2t_pl.lightning_module.DrivingModule` stores the model's
class path under ``MODEL_CLASS_KEY``, the arguments it was built with under ``MODEL_INIT_KEY``
(:func:`recorded_init_args`) and its weights under ``state_dict`` with the ``model.`` prefix.
Nothing in it is a pickled object, so it loads without executing code. :func:`load_model` builds
the model of a checkpoint from its recorded class and arguments (or a configured class).
"""

from __future__ import annotations

import importlib
import inspect
import pickle
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ma2t_pl.injection import EndToEndModel

MODEL_CLASS_KEY = "ma2t_model_class"
MODEL_INIT_KEY = "ma2t_model_init_args"
_PREFIX = "model."
_PLAIN = (type(None), bool, int, float, str)


def class_path(obj: object) -> str:
    """``module.QualName`` of a class, or of an object's class: what configs and checkpoints name."""
    cls = obj if isinstance(obj, type) else type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


def load_checkpoint(
    path: Path, map_location: Any = "cpu", weights_only: bool | None = True
) -> dict[str, Any]:
    """Read a checkpoint file (``weights_only=True`` unless told otherwise); errors name the file
    and say whether it is unreadable (truncated, not a checkpoint) or holds pickled objects."""

    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location=map_location, weights_only=weights_only)
    except pickle.UnpicklingError as err:
        if "Weights only load failed" not in str(err):
            raise ValueError(f"checkpoint {path} cannot be read: {_unreadable(err)}") from err
        raise ValueError(
            f"checkpoint {path} holds pickled objects, which weights_only=True does not load "
            f"(a checkpoint of another program?): {str(err).splitlines()[0]}"
        ) from err
    except Exception as err:  # torch raises several types for a truncated or foreign file
        raise ValueError(f"checkpoint {path} cannot be read: {_unreadable(err)}") from err


def _unreadable(err: Exception) -> str:
    first = str(err).split(". ")[0].splitlines()[0] if str(err) else ""
    return f"truncated, corrupt or not a PyTorch checkpoint ({type(err).__name__}: {first})"


def _is_plain(value: Any) -> bool:
    """Whether ``weights_only`` loading can hold ``value`` (no object of a class of ours)."""
    if isinstance(value, (tuple, list)):
        return all(_is_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _is_plain(v) for k, v in value.items())
    return isinstance(value, _PLAIN)


def _comparable(value: Any) -> Any:
    """Tuples as lists, so that a YAML list and a recorded tuple compare equal."""
    if isinstance(value, (tuple, list)):
        return [_comparable(v) for v in value]
    if isinstance(value, dict):
        return {k: _comparable(v) for k, v in value.items()}
    return value


def recorded_init_args(model: EndToEndModel) -> dict[str, Any]:
    """What a checkpoint records of ``model.init_args``: ``args``, the plain-valued arguments
    (numbers, strings, tuples of them), and ``unrecorded``, the names of arguments whose value is
    an object that differs from the parameter's default (rebuilding needs the config then)."""
    parameters = inspect.signature(type(model).__init__).parameters
    args: dict[str, Any] = {}
    unrecorded: list[str] = []
    for name, value in model.init_args.items():
        param = parameters.get(name)
        if param is not None and param.kind is inspect.Parameter.VAR_POSITIONAL:
            unrecorded.append(name)
        elif _is_plain(value):
            args[name] = value
        elif param is None or param.default is inspect.Parameter.empty or value != param.default:
            unrecorded.append(name)
    return {"args": args, "unrecorded": unrecorded}


def load_model_weights(model: nn.Module, path: Path, ckpt: Mapping[str, Any] | None = None) -> None:
    """Copy a checkpoint's model weights into ``model`` (``ckpt``: the file's contents, when
    already read), refusing another architecture."""

    ckpt = load_checkpoint(path) if ckpt is None else ckpt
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
            f"other shapes {wrong_shape[:5]} (another architecture or model size?): build the "
            "model with the config (--config) the checkpoint was trained with"
        )
    model.load_state_dict(weights)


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

    Without ``class_path`` the class recorded in the checkpoint is built. The arguments are
    ``init_args`` (a config's ``model.model.init_args``) updated with those the checkpoint
    recorded, which describe the weights it holds: where the two disagree, a warning names the
    argument and the checkpoint's value is used.
    """
    checkpoint = Path(checkpoint)
    ckpt = load_checkpoint(checkpoint)
    recorded_class = ckpt.get(MODEL_CLASS_KEY)
    if class_path is None:
        class_path = recorded_class
        if class_path is None:
            raise ValueError(
                f"checkpoint {checkpoint} records no model class ({MODEL_CLASS_KEY!r}): "
                "give --config or --model"
            )
    cls = import_class(class_path)
    args = dict(init_args or {})
    recorded = ckpt.get(MODEL_INIT_KEY)
    if recorded is not None and recorded_class is not None and import_class(recorded_class) is cls:
        for name, value in recorded["args"].items():
            if name in args and _comparable(args[name]) != _comparable(value):
                warnings.warn(
                    f"checkpoint {checkpoint} holds a model built with {name}={value!r}, the "
                    f"config says {args[name]!r}: using the checkpoint's",
                    UserWarning,
                    stacklevel=2,
                )
            args[name] = value
        missing = [n for n in recorded["unrecorded"] if n not in args]
        if missing:
            warnings.warn(
                f"checkpoint {checkpoint} could not record the model's {missing} (objects, not "
                "plain values): building it with their defaults; give --config if the weights do not fit",
                UserWarning,
                stacklevel=2,
            )
    model = cls(**args)
    load_model_weights(model, checkpoint, ckpt)
    return model.eval()
