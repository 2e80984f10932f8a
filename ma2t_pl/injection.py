"""How a model declares where adversarial noise may enter, and how that noise gets in.

The adversary knows no model. A model lists its :class:`InjectionPoint` s; during a forward pass
it routes every interface tensor through :meth:`EndToEndModel.inject` (an explicit call), or a
foreign model gets forward pre-hooks on named submodules via :func:`declare_injection_points`.
Either way the tensor meets the active :class:`NoiseInjector`, which adds one noise tensor per
point, creating it on first use with the tensor's own shape (batch first).
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class InjectionPoint:
    """One interface of a model where noise may be added.

    ``feeds`` names the loss of the nearest module downstream of the point (the sub-loss
    objective of the paper's ablation attacks each point on that loss). ``value_range`` bounds the
    perturbed tensor (images: pixels in [0, 1]); feature points are unbounded.
    """

    name: str
    description: str
    feeds: str
    kind: Literal["image", "feature"] = "feature"
    value_range: tuple[float, float] | None = None


class ModelOutput(NamedTuple):
    """Predictions for the metrics and one *unweighted* scalar loss per module."""

    outputs: dict[str, Any]
    losses: dict[str, Tensor]


NoiseInit = Callable[[str, Tensor], Tensor]


def zeros_init(name: str, x: Tensor) -> Tensor:
    return torch.zeros_like(x)


class NoiseInjector:
    """The noise of one forward pass: a tensor per enabled point, created on first use.

    ``points`` limits which points receive noise (``None`` = every point the model passes
    through). Pre-set ``noise`` tensors are used as given (the adversary reuses them across PGD
    steps); missing ones come from ``init`` and are made leaf tensors requiring grad. The clean
    tensor arriving at each point is kept in ``clean`` so projections can respect value ranges.
    """

    def __init__(
        self,
        points: set[str] | frozenset[str] | None = None,
        noise: Mapping[str, Tensor] | None = None,
        init: NoiseInit = zeros_init,
        requires_grad: bool = True,
    ) -> None:
        self.points = None if points is None else frozenset(points)
        self.noise: dict[str, Tensor] = dict(noise or {})
        self.init = init
        self.requires_grad = requires_grad
        self.clean: dict[str, Tensor] = {}
        self.seen: list[str] = []

    def enabled(self, name: str) -> bool:
        return self.points is None or name in self.points

    def apply(self, name: str, x: Tensor) -> Tensor:
        if name not in self.seen:
            self.seen.append(name)
        if not self.enabled(name):
            return x
        self.clean[name] = x.detach()
        delta = self.noise.get(name)
        if delta is None:
            delta = self.init(name, x.detach()).to(dtype=x.dtype).detach()
            delta.requires_grad_(self.requires_grad)
            self.noise[name] = delta
        if delta.shape != x.shape:
            raise ValueError(
                f"noise for injection point {name!r} has shape {tuple(delta.shape)}, "
                f"but the tensor there has shape {tuple(x.shape)}"
            )
        return x + delta.to(dtype=x.dtype)


class EndToEndModel(nn.Module):
    """Base of every model MA2T can train and attack.

    Subclasses set ``injection_points`` and ``module_names`` (the keys of the loss dict, in
    pipeline order) and implement :meth:`run`, calling :meth:`inject` on every interface tensor.
    """

    injection_points: tuple[InjectionPoint, ...] = ()
    module_names: tuple[str, ...] = ()

    def __init__(self) -> None:
        super().__init__()
        self._active_noise: NoiseInjector | None = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "__init__" in cls.__dict__:
            cls.__init__ = _recording_init(cls.__dict__["__init__"])  # type: ignore[method-assign]

    @property
    def init_args(self) -> dict[str, Any]:
        """The arguments the model was built with (its outermost ``__init__``, defaults filled
        in): what a checkpoint records so that the model can be rebuilt without its config."""
        return dict(self.__dict__.get("_init_args") or {})

    def forward(self, batch: Mapping[str, Any], noise: NoiseInjector | None = None) -> ModelOutput:
        with active_noise(self, noise):
            return self.run(batch)

    def run(self, batch: Mapping[str, Any]) -> ModelOutput:
        raise NotImplementedError

    def inject(self, name: str, x: Tensor) -> Tensor:
        noise = self._active_noise
        return x if noise is None else noise.apply(name, x)

    def point(self, name: str) -> InjectionPoint:
        for p in self.injection_points:
            if p.name == name:
                return p
        known = ", ".join(p.name for p in self.injection_points)
        raise KeyError(
            f"unknown injection point {name!r} for {type(self).__name__}; known: {known}"
        )


def _recording_init(init: Callable[..., None]) -> Callable[..., None]:
    """Wrap a subclass's ``__init__`` so that the outermost call records its bound arguments."""
    signature = inspect.signature(init)

    @functools.wraps(init)
    def recording_init(self: EndToEndModel, *args: Any, **kwargs: Any) -> None:
        outermost = "_init_args" not in self.__dict__
        if outermost:  # a subclass's __init__ calling super().__init__ records nothing more
            object.__setattr__(self, "_init_args", None)
        init(self, *args, **kwargs)
        if outermost:
            bound = signature.bind(self, *args, **kwargs)
            bound.apply_defaults()
            recorded = dict(list(bound.arguments.items())[1:])  # without self
            for name, param in signature.parameters.items():
                if param.kind is inspect.Parameter.VAR_KEYWORD:
                    recorded.update(recorded.pop(name, {}))
            object.__setattr__(self, "_init_args", recorded)

    return recording_init


@contextmanager
def active_noise(model: nn.Module, noise: NoiseInjector | None) -> Iterator[None]:
    previous = getattr(model, "_active_noise", None)
    model._active_noise = noise
    try:
        yield
    finally:
        model._active_noise = previous


def declare_injection_points(
    model: EndToEndModel, points: Mapping[str, str], arg_index: int = 0
) -> list[torch.utils.hooks.RemovableHandle]:
    """Inject noise at the input of named submodules, for models that do not call ``inject``.

    ``points`` maps an injection point name to the dotted path of the submodule whose
    ``arg_index``-th positional input carries the interface tensor (e.g. real UniAD's
    ``{"track_motion": "motion_head"}``). Returns the hook handles.
    """

    handles = []
    for name, path in points.items():
        model.point(name)  # fails early on a name the model did not declare
        try:
            sub = model.get_submodule(path)
        except AttributeError as err:
            raise KeyError(f"injection point {name!r}: no submodule {path!r} in the model") from err

        def hook(module: nn.Module, args: tuple, _name: str = name) -> tuple:
            args = list(args)
            args[arg_index] = model.inject(_name, args[arg_index])
            return tuple(args)

        handles.append(sub.register_forward_pre_hook(hook))
    return handles
