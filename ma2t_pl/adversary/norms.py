"""The three threat models of every attack: l-inf, l2 and l1 balls.

Each norm is a small object with ``random_init``, ``step`` and ``project`` so one PGD loop serves
all three; :func:`make_norm` is the one place that builds them. Everything is per sample:
dimension 0 is the batch, the norm is taken over all other dimensions together. Random starts:

- l-inf: uniform in the cube ``[-eps, eps]^d``.
- l2: a Gaussian vector normalised to the unit sphere (a uniform direction), scaled by a radius
  drawn uniformly from ``[0, eps]`` (uniform radius, not uniform volume: starts lie closer to the
  clean point than a volume-uniform draw would put them).
- l1: a Laplace vector normalised to the unit l1 sphere (a uniform point on that sphere), scaled
  by a radius drawn uniformly from ``[0, eps]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal

import torch
from torch import Tensor

NormName = Literal["linf", "l2", "l1"]
NORM_NAMES: tuple[str, ...] = ("linf", "l2", "l1")

# Guards a division by a per-sample norm that is exactly zero (a zero gradient gives a zero step).
_TINY = 1e-12

# Share of coordinates an l1 step moves: the top 1% of |grad|, the 99th percentile of the
# sparse l1 descent of Tramer & Boneh (2019).
DEFAULT_L1_SPARSITY = 0.01


def flat(x: Tensor) -> Tensor:
    """View a batch-first tensor as ``[B, d]`` (a 1-d tensor is B samples of one coordinate)."""
    return x.reshape(x.shape[0], -1)


def per_sample_norm(x: Tensor, p: float) -> Tensor:
    """The p-norm of every sample over all non-batch dimensions, shape ``[B]``."""
    return torch.linalg.vector_norm(flat(x), ord=p, dim=1)


def _broadcast(per_sample: Tensor, like: Tensor) -> Tensor:
    return per_sample.reshape((-1,) + (1,) * (like.dim() - 1))


def _uniform_radius(x: Tensor, eps: float) -> Tensor:
    return torch.rand(x.shape[0], dtype=x.dtype, device=x.device) * eps


def project_l1_ball(v: Tensor, eps: float) -> Tensor:
    """Exact Euclidean projection of every sample onto the l1 ball of radius ``eps``.

    Duchi et al. (2008), sort-based: with ``mu`` the sorted ``|v|`` (descending) and ``c`` its
    cumulative sum, ``rho = max{j : mu_j - (c_j - eps) / j > 0}``, ``theta = (c_rho - eps) / rho``
    and the projection is ``sign(v) * max(|v| - theta, 0)``. Samples already inside stay unchanged.
    """
    rows = flat(v)
    mag = rows.abs()
    mu = torch.sort(mag, dim=1, descending=True).values
    cums = torch.cumsum(mu, dim=1)
    j = torch.arange(1, rows.shape[1] + 1, dtype=rows.dtype, device=rows.device)
    # The condition holds on a prefix of j, so the count of true entries is rho.
    rho = ((mu - (cums - eps) / j) > 0).sum(dim=1, keepdim=True).clamp(min=1)
    theta = (cums.gather(1, rho - 1) - eps) / rho.to(rows.dtype)
    projected = torch.sign(rows) * (mag - theta).clamp(min=0)
    outside = mag.sum(dim=1, keepdim=True) > eps
    return torch.where(outside, projected, rows).reshape(v.shape)


@dataclass(frozen=True)
class Linf:
    """l-inf ball: sign steps, projection by clamping every coordinate."""

    eps: float
    step_size: float
    name: ClassVar[str] = "linf"
    p: ClassVar[float] = math.inf

    def random_init(self, x: Tensor) -> Tensor:
        return (torch.rand_like(x) * 2 - 1) * self.eps

    def step(self, grad: Tensor) -> Tensor:
        return self.step_size * torch.sign(grad)

    def project(self, delta: Tensor) -> Tensor:
        return delta.clamp(-self.eps, self.eps)


@dataclass(frozen=True)
class L2:
    """l2 ball: normalised-gradient steps, projection by radial rescaling."""

    eps: float
    step_size: float
    name: ClassVar[str] = "l2"
    p: ClassVar[float] = 2.0

    def random_init(self, x: Tensor) -> Tensor:
        direction = torch.randn_like(x)
        direction = direction / _broadcast(per_sample_norm(direction, 2).clamp(min=_TINY), x)
        return direction * _broadcast(_uniform_radius(x, self.eps), x)

    def step(self, grad: Tensor) -> Tensor:
        return self.step_size * grad / _broadcast(per_sample_norm(grad, 2).clamp(min=_TINY), grad)

    def project(self, delta: Tensor) -> Tensor:
        scale = (self.eps / per_sample_norm(delta, 2).clamp(min=_TINY)).clamp(max=1.0)
        return delta * _broadcast(scale, delta)


@dataclass(frozen=True)
class L1:
    """l1 ball: sparse steepest-ascent steps, exact projection (:func:`project_l1_ball`).

    A step moves only the ``ceil(sparsity * d)`` coordinates with the largest ``|grad|`` (at least
    one), each by ``step_size / k`` in the sign direction, so the step's l1 length is ``step_size``.
    """

    eps: float
    step_size: float
    sparsity: float = DEFAULT_L1_SPARSITY
    name: ClassVar[str] = "l1"
    p: ClassVar[float] = 1.0

    def random_init(self, x: Tensor) -> Tensor:
        direction = torch.distributions.Laplace(
            torch.zeros((), dtype=x.dtype, device=x.device),
            torch.ones((), dtype=x.dtype, device=x.device),
        ).sample(x.shape)
        direction = direction / _broadcast(per_sample_norm(direction, 1).clamp(min=_TINY), x)
        return direction * _broadcast(_uniform_radius(x, self.eps), x)

    def step(self, grad: Tensor) -> Tensor:
        rows = flat(grad)
        k = max(1, math.ceil(self.sparsity * rows.shape[1]))
        top = rows.abs().topk(k, dim=1).indices
        mask = torch.zeros_like(rows).scatter_(1, top, 1.0)
        return (self.step_size / k * torch.sign(rows) * mask).reshape(grad.shape)

    def project(self, delta: Tensor) -> Tensor:
        return project_l1_ball(delta, self.eps)


Norm = Linf | L2 | L1


def make_norm(
    name: NormName, eps: float, step_size: float, l1_sparsity: float = DEFAULT_L1_SPARSITY
) -> Norm:
    """The norm ``name`` with radius ``eps`` and step ``step_size`` (``l1_sparsity``: l1 only)."""
    if name == "linf":
        return Linf(eps, step_size)
    if name == "l2":
        return L2(eps, step_size)
    if name == "l1":
        return L1(eps, step_size, sparsity=l1_sparsity)
    raise ValueError(f"norm must be one of {', '.join(NORM_NAMES)}, got {name!r}")
