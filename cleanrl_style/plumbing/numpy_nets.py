"""Acting in numpy, derived from the scripts' torch networks.

Acting runs a network on a few observations per vector step, where torch's per-operator dispatch
costs more than the arithmetic (benchmarks/results/update_cost.md). `acting_forward` walks a
network's layers (nn.Sequential, nested or not, of Linear, Tanh, ReLU, LayerNorm and Identity)
into the same forward pass in numpy, on views of the parameters (on the CPU every optimizer step
shows in them; elsewhere `sync` copies them), and checks it once against the torch forward. A
layer it does not know, or an output that disagrees, makes it act in torch instead, with one
printed line: nothing here decides what the network computes.
"""

from __future__ import annotations

import sys

import numpy as np
import torch
import torch.nn as nn


class UnknownLayer(ValueError):
    """A layer that NumpyForward has no numpy counterpart for."""


def numpy_layers(network: nn.Module) -> list[tuple[str, tuple]]:
    """Each layer of `network` in order, as (kind, its parameters as numpy arrays); UnknownLayer elsewhere."""
    if isinstance(network, nn.Sequential):
        return [layer for module in network for layer in numpy_layers(module)]
    arrays = lambda *tensors: tuple(None if t is None else t.detach().cpu().numpy() for t in tensors)  # noqa: E731
    if isinstance(network, nn.Linear):
        return [("linear", arrays(network.weight, network.bias))]
    if isinstance(network, nn.LayerNorm) and len(network.normalized_shape) == 1:
        return [("layer_norm", (*arrays(network.weight, network.bias), network.eps))]
    if isinstance(network, (nn.Tanh, nn.ReLU, nn.Identity)):
        return [(type(network).__name__.lower(), ())]
    raise UnknownLayer(f"{type(network).__name__} has no numpy forward")


class NumpyForward:
    """`network`'s forward pass in numpy, float32 in and out."""

    def __init__(self, network: nn.Module):
        self.network = network
        self.sync()

    def sync(self) -> None:
        """Take the parameters anew: free on the CPU (views), a copy from another device."""
        self.layers = numpy_layers(self.network)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        for kind, params in self.layers:
            if kind == "linear":
                weight, bias = params
                x = x @ weight.T
                if bias is not None:
                    x = x + bias
            elif kind == "layer_norm":
                weight, bias, eps = params
                centred = x - x.mean(-1, keepdims=True)
                x = centred / np.sqrt((centred * centred).mean(-1, keepdims=True) + eps)
                if weight is not None:
                    x = x * weight
                if bias is not None:
                    x = x + bias
            elif kind == "tanh":
                x = np.tanh(x)
            elif kind == "relu":
                x = np.maximum(x, 0.0)
        return x


class TorchForward:
    """The same interface, running the torch network itself (for layers NumpyForward does not know)."""

    def __init__(self, network: nn.Module):
        self.network = network

    def sync(self) -> None:
        pass

    def __call__(self, x: np.ndarray) -> np.ndarray:
        device = next(self.network.parameters()).device
        with torch.inference_mode():
            return self.network(torch.as_tensor(x, device=device)).cpu().numpy()


def acting_forward(network: nn.Module, in_dim: int, name: str, reference: nn.Module | None = None,
                   rtol: float = 1e-4, atol: float = 1e-5) -> NumpyForward | TorchForward:
    """A numpy forward of `network` checked against `reference` (the module whose output acting needs;
    `network` itself by default) on a fixed batch of observations, or the torch forward with one line
    on stderr saying why."""
    try:
        forward = NumpyForward(network)
    except UnknownLayer as error:
        print(f"acting with {name} in torch: {error}", file=sys.stderr)
        return TorchForward(reference or network)
    obs = (3.0 * np.random.default_rng(0).standard_normal((64, in_dim))).astype(np.float32)
    expected, derived = TorchForward(reference or network)(obs), forward(obs)
    if expected.shape != derived.shape or not np.allclose(derived, expected, rtol=rtol, atol=atol):
        print(f"acting with {name} in torch: its numpy forward disagrees with the torch module", file=sys.stderr)
        return TorchForward(reference or network)
    return forward
