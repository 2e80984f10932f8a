"""Reading the model-output and batch fields a metric needs, with errors that name the field."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from torch import Tensor


def field(source: Mapping[str, Any], key: str, where: str, shape: Sequence[int | None]) -> Tensor:
    """``source[key]`` checked to be a tensor of ``len(shape)`` dims; ``None`` matches any size."""

    if key not in source:
        raise KeyError(f"{where}[{key!r}] is missing; the metric needs it")
    value = source[key]
    if not isinstance(value, Tensor):
        raise TypeError(f"{where}[{key!r}] must be a tensor, got {type(value).__name__}")
    want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
    if value.dim() != len(shape) or any(
        s is not None and s != n for s, n in zip(shape, value.shape, strict=True)
    ):
        raise ValueError(f"{where}[{key!r}] must have shape {want}, got {list(value.shape)}")
    return value


def same_batch(*tensors: Tensor) -> int:
    """The common batch size (first dim) of the given tensors."""

    sizes = {t.shape[0] for t in tensors}
    if len(sizes) != 1:
        raise ValueError(f"outputs and batch disagree on the batch size: {sorted(sizes)}")
    return sizes.pop()
