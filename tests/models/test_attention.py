"""The copy-free attention is nn.MultiheadAttention: same parameters, init, values, gradients."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from ma2t_pl.models.layers import MultiHeadAttention, mlp


def _pair(dim: int = 32, heads: int = 4) -> tuple[nn.MultiheadAttention, MultiHeadAttention]:
    torch.manual_seed(0)
    reference = nn.MultiheadAttention(dim, heads, batch_first=True)
    torch.manual_seed(0)
    ours = MultiHeadAttention(dim, heads)
    return reference, ours


def test_same_parameters_and_initialisation_for_the_same_seed() -> None:
    reference, ours = _pair()
    ref_state, our_state = reference.state_dict(), ours.state_dict()
    assert list(ref_state) == list(our_state)
    for name, value in ref_state.items():
        assert torch.equal(value, our_state[name]), name

    # both draw as many random numbers: the modules built after them get the same init too
    torch.manual_seed(0)
    nn.MultiheadAttention(32, 4, batch_first=True)
    after_reference = torch.rand(3)
    torch.manual_seed(0)
    MultiHeadAttention(32, 4)
    assert torch.equal(torch.rand(3), after_reference)


@pytest.mark.parametrize(("queries", "keys"), [(5, 40), (40, 5), (9, 9)])
def test_values_and_gradients_equal_torch_multihead_attention(queries: int, keys: int) -> None:
    reference, ours = _pair()
    with torch.no_grad():  # non-zero biases, so a mix-up of the q / k / v slices shows
        for module in (reference, ours):
            module.in_proj_bias.copy_(torch.linspace(-1, 1, module.in_proj_bias.numel()))
            module.out_proj.bias.fill_(0.3)
    x = torch.randn(3, queries, 32, requires_grad=True)
    context = torch.randn(3, keys, 32, requires_grad=True)

    expected = reference(x, context, context, need_weights=False)[0]
    actual = ours(x, context)
    torch.testing.assert_close(actual, expected, rtol=1e-5, atol=1e-6)

    ref_grads = torch.autograd.grad(expected.square().sum(), [x, context, *reference.parameters()])
    our_grads = torch.autograd.grad(actual.square().sum(), [x, context, *ours.parameters()])
    for ref_grad, our_grad in zip(ref_grads, our_grads, strict=True):
        torch.testing.assert_close(our_grad, ref_grad, rtol=1e-4, atol=1e-5)


def test_loads_a_torch_multihead_attention_checkpoint() -> None:
    torch.manual_seed(1)
    reference = nn.MultiheadAttention(32, 4, batch_first=True)
    ours = MultiHeadAttention(32, 4)
    ours.load_state_dict(reference.state_dict())  # strict: the same keys and shapes
    x = torch.randn(2, 6, 32)
    torch.testing.assert_close(ours(x, x), reference(x, x, x, need_weights=False)[0])


def test_dim_not_divisible_by_heads_is_rejected() -> None:
    with pytest.raises(ValueError, match="not divisible by 3 heads"):
        MultiHeadAttention(32, 3)


def test_mlp_on_a_sequence_is_differentiable_twice() -> None:
    """The mlp's ReLU is out of place: its input (a view of the Linear's product) stays intact."""
    torch.manual_seed(0)
    block = mlp(8, 16, 8)
    x = torch.randn(2, 5, 8, requires_grad=True)
    hidden = block[0](x)
    out = block[2](block[1](hidden))
    assert hidden._version == 0
    (grad,) = torch.autograd.grad(out.sum(), x, create_graph=True)
    assert grad.shape == x.shape
