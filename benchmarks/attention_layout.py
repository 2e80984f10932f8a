"""Clean step and PGD inner iteration with ``nn.MultiheadAttention`` layers against ours.

UniAD-mini is built twice from the same weights: once with the project's copy-free
``MultiHeadAttention`` and out-of-place mlp ReLU, once with the layers it had before
(``nn.MultiheadAttention`` batch-first and an in-place ReLU). Steps are interleaved round by round,
one untimed then one timed step each, as in ``step_time.py``::

    python -m benchmarks.attention_layout [--rounds 8]    # from the repository root
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable
from dataclasses import replace

import torch
from torch import Tensor, nn

import ma2t_pl.models.layers as layers
from benchmarks.step_time import (
    first_batch,
    inner_step,
    interleaved_times,
    method_settings,
    train_step,
)
from ma2t_pl.models import UniADMini


class TorchAttention(nn.MultiheadAttention):
    """``nn.MultiheadAttention`` behind the project's ``(query, context)`` call."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__(dim, heads, batch_first=True)

    def forward(self, query: Tensor, context: Tensor) -> Tensor:  # type: ignore[override]
        return super().forward(query, context, context, need_weights=False)[0]


def inplace_relu_mlp(dim_in: int, dim_hidden: int, dim_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(dim_in, dim_hidden), nn.ReLU(inplace=True), nn.Linear(dim_hidden, dim_out)
    )


def build(old_layers: bool) -> UniADMini:
    saved = layers.MultiHeadAttention, layers.mlp
    if old_layers:
        layers.MultiHeadAttention, layers.mlp = TorchAttention, inplace_relu_mlp
    try:
        torch.manual_seed(0)
        return UniADMini().train()
    finally:
        layers.MultiHeadAttention, layers.mlp = saved


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=8)
    args = parser.parse_args(argv)
    batch = first_batch(None, None, 4)
    one_iteration = replace(method_settings("ma2t", "uniad_mini")[0], steps=1)
    models = {"nn.MultiheadAttention": build(True), "MultiHeadAttention": build(False)}
    models["MultiHeadAttention"].load_state_dict(models["nn.MultiheadAttention"].state_dict())
    with torch.no_grad():
        old, new = (m(batch).losses for m in models.values())
    print(f"largest loss difference {max(abs(float(old[k] - new[k])) for k in old):.2e}")

    optimizers = {k: torch.optim.AdamW(m.parameters(), lr=0.0) for k, m in models.items()}
    steps: dict[str, Callable[[], None]] = {}
    for name, model in models.items():
        steps[f"{name} clean"] = lambda m=model, o=optimizers[name]: train_step(
            m, o, batch, None, 0.0, False
        )
        steps[f"{name} inner"] = lambda m=model: inner_step(m, batch, one_iteration, False)
    rounds = interleaved_times(steps, warmup=1, repeats=args.rounds)
    times = {name: statistics.median(values) for name, values in rounds.items()}
    for name in models:
        clean, inner = times[f"{name} clean"], times[f"{name} inner"]
        print(
            f"{name:>22}: clean step {clean:.3f} s, inner iteration {inner:.3f} s, "
            f"floor x{1 + 5 * inner / clean:.2f}"
        )


if __name__ == "__main__":
    main()
