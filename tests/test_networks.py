"""The pair networks (first layer split into a state half and a particle half) compute the concatenation MLP."""

from __future__ import annotations

import torch

from composable_sql.models.networks import PairMLP


def concatenated(net: PairMLP, state: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """relu(W [s; x] + b) through the same layers, the state copied to every particle (W = [W_s, W_a])."""
    if other.dim() == state.dim() + 1:
        state = state.unsqueeze(-2).expand(*other.shape[:-1], state.shape[-1])
    w = torch.cat([net.state_in.weight, net.other_in.weight], dim=1)
    h = torch.relu(torch.cat([state, other], dim=-1) @ w.T + net.state_in.bias)
    for layer in net.body:
        h = layer(h) if isinstance(layer, torch.nn.Linear) else torch.relu(h)
    return net.head(h)


def test_pair_mlp_is_the_concatenation_mlp_in_values_and_gradients():
    torch.manual_seed(0)
    net = PairMLP(7, 3, (32, 32), 2)
    for other_shape in ((5, 4, 3), (5, 3)):  # particles per state, one per state
        state = torch.randn(5, 7, requires_grad=True)
        other = torch.randn(*other_shape, requires_grad=True)
        got = net(state, other)
        want = concatenated(net, state, other)
        assert got.shape == (*other_shape[:-1], 2)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
        g_got = torch.autograd.grad(got.square().sum(), [state, other, *net.parameters()])
        g_want = torch.autograd.grad(want.square().sum(), [state, other, *net.parameters()])
        for a, b in zip(g_got, g_want, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)

