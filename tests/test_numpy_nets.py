"""plumbing.numpy_nets: flat parameters that the modules view, the layers' backward passes against
autograd, the gradient-norm clip and Adam against torch's, and Adam's state as torch's own."""

import numpy as np
import pytest
import torch
import torch.nn as nn

from cleanrl_style.plumbing.numpy_nets import (FlatAdam, FlatParameters, clip_grad_norm, layer, layer_norm_backward,
                                               layer_norm_forward, linear_layers, tanh_mlp_backward, tanh_mlp_forward)


def tanh_mlp(seed: int = 0) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(5, 16), nn.Tanh(), nn.Linear(16, 16), nn.Tanh(), nn.Linear(16, 3))


def test_the_modules_view_the_flat_buffers():
    network = tanh_mlp()
    before = {name: value.clone() for name, value in network.state_dict().items()}
    flat = FlatParameters(list(network.parameters()))
    assert flat.values.size == sum(p.numel() for p in network.parameters())
    for name, value in network.state_dict().items():
        torch.testing.assert_close(value, before[name], rtol=0, atol=0)
    flat.values[:] = 2.0  # a write to the buffer is a write to the module, and to its gradient
    flat.grads[:] = 3.0
    assert all((p == 2.0).all() and (p.grad == 3.0).all() for p in network.parameters())
    np.testing.assert_array_equal(linear_layers(network)[0].weight, 2.0)


def test_the_tanh_mlp_backward_is_autograds():
    network = tanh_mlp()
    reference = tanh_mlp()
    FlatParameters(list(network.parameters()))
    rng = np.random.default_rng(0)
    x = rng.normal(size=(32, 5)).astype(np.float32)
    d_out = rng.normal(size=(32, 3)).astype(np.float32)
    layers = linear_layers(network)
    outputs = tanh_mlp_forward(layers, x)
    tanh_mlp_backward(layers, outputs, d_out)
    y = reference(torch.from_numpy(x))
    np.testing.assert_allclose(outputs[-1], y.detach().numpy(), atol=1e-6)
    (y * torch.from_numpy(d_out)).sum().backward()
    for mine, theirs in zip(network.parameters(), reference.parameters()):
        np.testing.assert_allclose(mine.grad.numpy(), theirs.grad.numpy(), atol=1e-5)
    tanh_mlp_backward(layers, outputs, d_out)  # a second call sets the gradients again, adding nothing
    for mine, theirs in zip(network.parameters(), reference.parameters()):
        np.testing.assert_allclose(mine.grad.numpy(), theirs.grad.numpy(), atol=1e-5)


def test_the_layer_norm_is_torchs_forward_and_backward():
    norm, reference = nn.LayerNorm(8), nn.LayerNorm(8)
    with torch.no_grad():
        for module in (norm, reference):  # away from the identity, so that gain and shift matter
            module.weight.copy_(torch.linspace(0.5, 1.5, 8))
            module.bias.copy_(torch.linspace(-0.3, 0.3, 8))
    FlatParameters(list(norm.parameters()))
    rng = np.random.default_rng(1)
    x = (3 * rng.normal(size=(16, 8)) + 1).astype(np.float32)
    d_y = rng.normal(size=(16, 8)).astype(np.float32)
    y, normalised, inv_std = layer_norm_forward(layer(norm), x, norm.eps)
    x_torch = torch.from_numpy(x).requires_grad_()
    y_torch = reference(x_torch)
    np.testing.assert_allclose(y, y_torch.detach().numpy(), atol=1e-5)
    d_x = layer_norm_backward(layer(norm), normalised, inv_std, d_y)
    (y_torch * torch.from_numpy(d_y)).sum().backward()
    np.testing.assert_allclose(d_x, x_torch.grad.numpy(), atol=1e-5)
    np.testing.assert_allclose(norm.weight.grad.numpy(), reference.weight.grad.numpy(), atol=1e-5)
    np.testing.assert_allclose(norm.bias.grad.numpy(), reference.bias.grad.numpy(), atol=1e-5)


@pytest.mark.parametrize("max_norm", [0.1, 1e6], ids=["clipping", "under-the-norm"])
def test_the_gradient_clip_is_torchs(max_norm):
    network, reference = tanh_mlp(), tanh_mlp()
    flat = FlatParameters(list(network.parameters()))
    rng = np.random.default_rng(2)
    flat.grads[:] = rng.normal(size=flat.grads.size)
    for mine, theirs in zip(network.parameters(), reference.parameters()):
        theirs.grad = mine.grad.clone()
    norm = clip_grad_norm(flat.grads, max_norm)
    torch_norm = nn.utils.clip_grad_norm_(reference.parameters(), max_norm)
    assert norm == pytest.approx(torch_norm.item(), rel=1e-5)
    for mine, theirs in zip(network.parameters(), reference.parameters()):
        np.testing.assert_allclose(mine.grad.numpy(), theirs.grad.numpy(), rtol=1e-5, atol=1e-7)


def two_groups(network: nn.Sequential) -> list[dict]:
    return [{"params": network[0].parameters(), "lr": 1e-2}, {"params": list(network[2].parameters())
                                                                    + list(network[4].parameters()), "lr": 3e-3}]


def test_adam_is_torchs_with_two_groups_a_schedule_and_a_checkpoint_between():
    network, reference = tanh_mlp(), tanh_mlp()
    adam = FlatAdam(torch.optim.Adam(two_groups(network), fused=True))
    optimizer = torch.optim.Adam(two_groups(reference), fused=True)
    rng = np.random.default_rng(3)
    for step in range(30):
        if step == 10:  # a schedule changes the groups' step sizes
            for group in (*adam.optimizer.param_groups, *optimizer.param_groups):
                group["lr"] *= 0.5
        if step == 20:  # a checkpoint of the numpy Adam goes on in a fresh one, and loads into torch's
            state = adam.optimizer.state_dict()
            adam = FlatAdam(torch.optim.Adam(two_groups(network), fused=True))
            adam.optimizer.load_state_dict(state)
            adam.attach()
            check = torch.optim.Adam(two_groups(tanh_mlp()), fused=True)
            check.load_state_dict(state)
            for theirs in check.state.values():
                assert float(theirs["step"]) == 20.0
        grads = rng.normal(size=adam.flat.grads.size).astype(np.float32)
        adam.flat.grads[:] = grads
        for mine, theirs in zip(network.parameters(), reference.parameters()):
            theirs.grad = mine.grad.clone()
        adam.step()
        optimizer.step()
    for mine, theirs in zip(network.parameters(), reference.parameters()):
        np.testing.assert_allclose(mine.detach().numpy(), theirs.detach().numpy(), atol=1e-6)
    for mine, theirs in zip(adam.optimizer.state.values(), optimizer.state.values()):
        assert float(mine["step"]) == float(theirs["step"]) == 30.0
        np.testing.assert_allclose(mine["exp_avg"].numpy(), theirs["exp_avg"].numpy(), atol=1e-6)
        np.testing.assert_allclose(mine["exp_avg_sq"].numpy(), theirs["exp_avg_sq"].numpy(), rtol=1e-5)


def test_adam_refuses_what_it_does_not_implement():
    with pytest.raises(ValueError, match="weight decay"):
        FlatAdam(torch.optim.Adam(tanh_mlp().parameters(), weight_decay=0.1))
    with pytest.raises(ValueError, match="weight decay"):
        FlatAdam(torch.optim.Adam(tanh_mlp().parameters(), amsgrad=True))
