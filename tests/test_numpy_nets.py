"""Tests of cleanrl_style/plumbing/numpy_nets.py: the numpy forward derived from a torch network's
layers, its check against the torch forward, and acting in torch where it cannot be derived."""

import numpy as np
import pytest
import torch
import torch.nn as nn

from cleanrl_style.plumbing.numpy_nets import NumpyForward, TorchForward, UnknownLayer, acting_forward, numpy_layers


def observations(rows: int = 32, dim: int = 5) -> np.ndarray:
    return np.random.default_rng(0).normal(0, 2, size=(rows, dim)).astype(np.float32)


@pytest.mark.parametrize("network", [
    nn.Sequential(nn.Linear(5, 16), nn.Tanh(), nn.Linear(16, 16), nn.Tanh(), nn.Linear(16, 3)),
    nn.Sequential(nn.Linear(5, 16), nn.LayerNorm(16), nn.ReLU(), nn.Linear(16, 3)),
    nn.Sequential(nn.Sequential(nn.Linear(5, 8), nn.ReLU(), nn.Linear(8, 2)), nn.Tanh()),  # nested, as ppo_continuous
    nn.Sequential(nn.Linear(5, 8, bias=False), nn.LayerNorm(8, elementwise_affine=False), nn.Identity(), nn.Linear(8, 2)),
], ids=["tanh-mlp", "layer-norm-relu", "nested-squashed", "no-bias-no-affine"])
def test_the_numpy_forward_is_the_torch_forward(network):
    torch.manual_seed(0)
    for module in network.modules():  # LayerNorm away from the identity
        if isinstance(module, nn.LayerNorm) and module.weight is not None:
            nn.init.uniform_(module.weight, 0.5, 1.5)
            nn.init.uniform_(module.bias, -0.3, 0.3)
    obs = observations()
    forward = acting_forward(network, 5, "the network")
    assert isinstance(forward, NumpyForward)
    expected = network(torch.from_numpy(obs)).detach().numpy()
    np.testing.assert_allclose(forward(obs), expected, rtol=1e-5, atol=1e-6)
    assert forward(obs).dtype == np.float32


def test_the_numpy_forward_follows_in_place_updates_without_a_sync():
    torch.manual_seed(0)
    network = nn.Sequential(nn.Linear(5, 8), nn.ReLU(), nn.Linear(8, 1))
    forward = NumpyForward(network)
    obs = observations()
    before = forward(obs).copy()
    optimizer = torch.optim.Adam(network.parameters(), lr=0.1)
    network(torch.from_numpy(obs)).sum().backward()
    optimizer.step()
    assert not np.allclose(forward(obs), before)
    np.testing.assert_allclose(forward(obs), network(torch.from_numpy(obs)).detach().numpy(), rtol=1e-5, atol=1e-6)


def test_each_layer_kind_is_named_and_an_unknown_one_raises():
    kinds = [kind for kind, _ in numpy_layers(nn.Sequential(nn.Linear(2, 3), nn.Tanh(), nn.LayerNorm(3), nn.ReLU()))]
    assert kinds == ["linear", "tanh", "layer_norm", "relu"]
    with pytest.raises(UnknownLayer, match="^ELU has no numpy forward$"):
        numpy_layers(nn.Sequential(nn.Linear(2, 3), nn.ELU()))
    with pytest.raises(UnknownLayer, match="^LayerNorm"):  # over two axes: not the forward written here
        numpy_layers(nn.LayerNorm((2, 3)))


def test_an_unknown_layer_acts_in_torch_with_one_line(capsys):
    torch.manual_seed(0)
    network = nn.Sequential(nn.Linear(5, 8), nn.SiLU(), nn.Linear(8, 2))
    forward = acting_forward(network, 5, "the actor")
    assert isinstance(forward, TorchForward)
    assert capsys.readouterr().err == "acting with the actor in torch: SiLU has no numpy forward\n"
    obs = observations()
    np.testing.assert_allclose(forward(obs), network(torch.from_numpy(obs)).detach().numpy(), rtol=1e-6)


def test_a_forward_that_disagrees_with_its_module_acts_in_torch_with_one_line(capsys):
    # the module's own forward doubles the layers' output: walking the layers alone would act wrongly
    class Doubled(nn.Module):
        def __init__(self):
            super().__init__()
            self.network = nn.Sequential(nn.Linear(5, 8), nn.Tanh(), nn.Linear(8, 2))

        def forward(self, x):
            return 2 * self.network(x)

    module = Doubled()
    forward = acting_forward(module.network, 5, "the Q network", reference=module)
    assert isinstance(forward, TorchForward)
    assert capsys.readouterr().err == "acting with the Q network in torch: its numpy forward disagrees with the torch module\n"
    obs = observations()
    np.testing.assert_allclose(forward(obs), module(torch.from_numpy(obs)).detach().numpy(), rtol=1e-6)
