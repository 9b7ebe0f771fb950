"""The scripts' small networks trained without autograd, on the CPU: their parameters in one flat
buffer, the forward and backward passes of their layers in numpy, and torch's Adam and
gradient-norm clip applied to that buffer.

For MLPs of a few thousand weights and minibatches of a few hundred rows, a torch gradient step
spends most of its time in per-operator dispatch, autograd's graph and the optimizer's
per-tensor bookkeeping, not in arithmetic (benchmarks/results/update_cost.md). The same float32
arithmetic in numpy, on buffers allocated once, costs a fraction of that. Each script derives
its loss's gradient with respect to its networks' outputs by hand and calls the backward passes
here; tests check every gradient against autograd's.

The torch modules and the torch optimizer stay the owners of the numbers: the parameters, their
gradients and Adam's moments become views of flat buffers, so `state_dict()` (and so the
checkpoints and saved models), the numpy acting and the shared weights of --pipeline see every
step, and a checkpoint resumes under either update.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn


class FlatParameters:
    """Parameters moved, in the order given, into one flat float32 buffer, and their gradients into
    another of the same layout; their modules keep views of both (`param.data`, `param.grad`). CPU only."""

    def __init__(self, params: list[nn.Parameter]):
        if any(p.device.type != "cpu" for p in params):
            raise ValueError("FlatParameters needs the parameters on the CPU")
        self.tensor = torch.cat([p.detach().reshape(-1) for p in params]).float()
        self.grad_tensor = torch.zeros_like(self.tensor)
        self.slices: dict[int, slice] = {}
        offset = 0
        for p in params:
            n = p.numel()
            self.slices[id(p)] = slice(offset, offset + n)
            p.data = self.tensor[offset:offset + n].view_as(p)
            p.grad = self.grad_tensor[offset:offset + n].view_as(p)
            offset += n
        self.values, self.grads = self.tensor.numpy(), self.grad_tensor.numpy()


class Layer(NamedTuple):
    """Numpy views of a Linear or LayerNorm layer's parameters (weight, bias) and their gradients."""

    weight: np.ndarray
    bias: np.ndarray
    weight_grad: np.ndarray
    bias_grad: np.ndarray


def layer(module: nn.Linear | nn.LayerNorm) -> Layer:
    """The numpy views of a layer whose parameters lie in a FlatParameters buffer."""
    return Layer(module.weight.detach().numpy(), module.bias.detach().numpy(), module.weight.grad.numpy(),
                 module.bias.grad.numpy())


def linear_layers(network: nn.Sequential) -> list[Layer]:
    return [layer(m) for m in network if isinstance(m, nn.Linear)]


def tanh_mlp_forward(layers: list[Layer], x: np.ndarray) -> list[np.ndarray]:
    """The forward pass of Linear-Tanh-...-Linear: every layer's output (the last is the network's),
    kept for `tanh_mlp_backward`; the input is the first entry."""
    outputs = [x]
    for i, lay in enumerate(layers):
        y = outputs[-1] @ lay.weight.T
        y += lay.bias
        if i < len(layers) - 1:
            np.tanh(y, out=y)
        outputs.append(y)
    return outputs


def linear_backward(lay: Layer, x: np.ndarray, d_y: np.ndarray, need_input_grad: bool = True) -> np.ndarray | None:
    """y = x W^T + b: write dL/dW and dL/db into the layer's gradient views; return dL/dx."""
    np.matmul(d_y.T, x, out=lay.weight_grad)
    d_y.sum(axis=0, out=lay.bias_grad)
    return d_y @ lay.weight if need_input_grad else None


def tanh_mlp_backward(layers: list[Layer], outputs: list[np.ndarray], d_out: np.ndarray) -> None:
    """Backpropagate dL/d(output) through `tanh_mlp_forward`'s network, writing every parameter's
    gradient (no accumulation: each call sets them). The input needs no gradient."""
    d = d_out
    for i in reversed(range(len(layers))):
        d = linear_backward(layers[i], outputs[i], d, need_input_grad=i > 0)
        if i > 0:
            d *= 1.0 - outputs[i] * outputs[i]  # tanh' from tanh's output


def layer_norm_forward(lay: Layer, x: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """nn.LayerNorm over the last axis: its output, the normalised input and 1/std (for the backward)."""
    centred = x - x.mean(-1, keepdims=True)
    inv_std = 1.0 / np.sqrt((centred * centred).mean(-1, keepdims=True) + eps)
    normalised = centred * inv_std
    return normalised * lay.weight + lay.bias, normalised, inv_std


def layer_norm_backward(lay: Layer, normalised: np.ndarray, inv_std: np.ndarray, d_y: np.ndarray) -> np.ndarray:
    """Write the LayerNorm's gain and shift gradients; return dL/dx."""
    (d_y * normalised).sum(axis=0, out=lay.weight_grad)
    d_y.sum(axis=0, out=lay.bias_grad)
    d_normalised = d_y * lay.weight
    return inv_std * (d_normalised - d_normalised.mean(-1, keepdims=True)
                      - normalised * (d_normalised * normalised).mean(-1, keepdims=True))


def clip_grad_norm(grads: np.ndarray, max_norm: float) -> float:
    """nn.utils.clip_grad_norm_ on a flat gradient: scale it to at most `max_norm`; return its norm before."""
    norm = float(np.sqrt(np.dot(grads, grads)))
    coef = max_norm / (norm + 1e-6)
    if coef < 1.0:
        grads *= np.float32(coef)
    return norm


class FlatAdam:
    """torch.optim.Adam's step (the formula of its fused CPU kernel, bias corrections included) in
    numpy on a FlatParameters buffer. The torch optimizer keeps the hyperparameters (each group's lr,
    which a schedule may change, betas, eps) and the state; its state's tensors become views of
    flat buffers, so `optimizer.state_dict()` is torch's own. Call `attach` again after
    `optimizer.load_state_dict`, which replaces the state's tensors. The parameters are laid out in
    the optimizer's order, each group a slice of the buffer."""

    def __init__(self, optimizer: torch.optim.Adam):
        self.optimizer = optimizer
        self.flat = FlatParameters([p for group in optimizer.param_groups for p in group["params"]])
        for group in optimizer.param_groups:
            if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
                raise ValueError("FlatAdam implements Adam without weight decay, amsgrad or maximize")
        self.scratch = np.empty_like(self.flat.values)
        self.attach()

    def attach(self) -> None:
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        exp_avg, exp_avg_sq = torch.zeros_like(self.flat.tensor), torch.zeros_like(self.flat.tensor)
        steps = torch.zeros(len(params))
        self.group_slices = [slice(self.flat.slices[id(group["params"][0])].start,
                                   self.flat.slices[id(group["params"][-1])].stop) for group in self.optimizer.param_groups]
        for i, p in enumerate(params):
            state, span = self.optimizer.state[p], self.flat.slices[id(p)]
            if state:  # a checkpoint's moments
                exp_avg[span] = state["exp_avg"].reshape(-1)
                exp_avg_sq[span] = state["exp_avg_sq"].reshape(-1)
                steps[i] = float(state["step"])
            state["exp_avg"], state["exp_avg_sq"] = exp_avg[span].view_as(p), exp_avg_sq[span].view_as(p)
            state["step"] = steps[i]
        if len(set(steps.tolist())) > 1:
            raise ValueError("FlatAdam needs every parameter at the same step")
        self.exp_avg, self.exp_avg_sq, self.steps = exp_avg.numpy(), exp_avg_sq.numpy(), steps.numpy()

    def step(self) -> None:
        grads, m, v, tmp = self.flat.grads, self.exp_avg, self.exp_avg_sq, self.scratch
        self.steps += 1.0
        step = float(self.steps[0])
        for group, span in zip(self.optimizer.param_groups, self.group_slices):
            beta1, beta2 = group["betas"]
            g, m_, v_, t = grads[span], m[span], v[span], tmp[span]
            np.subtract(g, m_, out=t)  # m <- lerp(m, g, 1 - beta1)
            t *= np.float32(1.0 - beta1)
            m_ += t
            v_ *= np.float32(beta2)
            np.multiply(g, g, out=t)
            t *= np.float32(1.0 - beta2)
            v_ += t
            step_size = group["lr"] / (1.0 - beta1 ** step)
            np.sqrt(v_, out=t)
            t *= np.float32(1.0 / np.sqrt(1.0 - beta2 ** step))
            t += np.float32(group["eps"])
            np.divide(m_, t, out=t)
            t *= np.float32(step_size)
            self.flat.values[span] -= t
