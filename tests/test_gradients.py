"""Tests of cleanrl_style/plumbing/gradients.py: one optimizer step on a loss, eager or compiled, on
hand-built cases; the compiled step against the eager one; the count of compiles; the fall-back to
eager where compiling fails."""

import os
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch
import torch.nn as nn

from cleanrl_style.plumbing import gradients
from cleanrl_style.plumbing.gradients import GradientStep


def linear_loss(network: nn.Linear):
    """loss(x) = sum(w . x) + b over the rows: its gradient is (sum of x, number of rows)."""
    def loss(x):
        value = network(x).sum()
        return value, {"loss": value.detach()}
    return loss


@pytest.mark.compiled
@pytest.mark.parametrize("compile", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["eager", "compiled"])
def test_one_sgd_step_moves_the_weights_by_the_gradient(compile):
    network = nn.Linear(3, 1)
    with torch.no_grad():
        network.weight.copy_(torch.tensor([[1.0, 2.0, 3.0]]))
        network.bias.fill_(0.5)
    step = GradientStep(linear_loss(network), network, torch.optim.SGD(network.parameters(), lr=0.1), compile=compile)
    x = torch.tensor([[1.0, 0.0, 2.0], [3.0, 1.0, 0.0]])
    stats = step(x)
    assert stats["loss"].item() == pytest.approx(1 + 6 + 3 + 2 + 2 * 0.5)
    torch.testing.assert_close(network.weight, torch.tensor([[1.0 - 0.4, 2.0 - 0.1, 3.0 - 0.2]]))
    torch.testing.assert_close(network.bias, torch.tensor([0.5 - 0.2]))


@pytest.mark.compiled
@pytest.mark.parametrize("compile", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["eager", "compiled"])
def test_the_gradient_is_clipped_to_its_global_norm(compile):
    # gradient (4, 1, 2 | 2): norm 5, clipped to 1, so SGD of lr 1 moves the weights by gradient / 5
    network = nn.Linear(3, 1)
    before = [p.detach().clone() for p in network.parameters()]
    step = GradientStep(linear_loss(network), network, torch.optim.SGD(network.parameters(), lr=1.0),
                        max_grad_norm=1.0, compile=compile)
    step(torch.tensor([[1.0, 0.0, 2.0], [3.0, 1.0, 0.0]]))
    moved = torch.cat([(b - p.detach()).ravel() for b, p in zip(before, network.parameters())])
    torch.testing.assert_close(moved, torch.tensor([4.0, 1.0, 2.0, 2.0]) / 5, rtol=1e-4, atol=1e-5)


@pytest.mark.compiled
@pytest.mark.slow
def test_compiled_adam_steps_are_the_eager_ones_and_compile_once_over_batch_sizes():
    # a network of tanh and LayerNorm, Adam on two groups, minibatches of changing size: the same
    # weights after 12 steps, in one graph
    torch.manual_seed(0)

    def network():
        torch.manual_seed(0)
        return nn.Sequential(nn.Linear(4, 24), nn.LayerNorm(24), nn.Tanh(), nn.Linear(24, 2))

    def mse(net):
        def loss(x, y):
            value = ((net(x) - y) ** 2).mean()
            return value, {"loss": value.detach()}
        return loss

    nets, steps = [network(), network()], []
    for net, compile in zip(nets, [True, False]):
        optimizer = torch.optim.Adam([{"params": net[:2].parameters(), "lr": 1e-2},
                                      {"params": net[3].parameters(), "lr": 3e-3}], fused=True)
        steps.append(GradientStep(mse(net), net, optimizer, max_grad_norm=0.5, compile=compile, dynamic_batch=True))
    rng = np.random.default_rng(0)
    for size in [64, 63, 61, 64, 17, 40, 64, 63, 2, 64, 50, 33]:
        x, y = (torch.from_numpy(rng.normal(size=(size, d)).astype(np.float32)) for d in (4, 2))
        compiled, eager = steps[0](x, y), steps[1](x, y)
        assert compiled["loss"].item() == pytest.approx(eager["loss"].item(), rel=1e-5)
    for mine, theirs in zip(*(net.parameters() for net in nets)):
        torch.testing.assert_close(mine, theirs, atol=1e-5, rtol=1e-4)
    assert steps[0].compiles == 1 and steps[1].compiles == 0


@pytest.mark.compiled
@pytest.mark.slow
def test_the_first_compiled_step_prints_its_compile_time_once(monkeypatch, capsys):
    probes = []  # the compiler's probes run beside the first step alone, in a thread joined before it returns
    monkeypatch.setattr(gradients, "probe_compiler", lambda: probes.append(threading.current_thread().name))
    torch.manual_seed(0)
    network = nn.Linear(7, 3)  # a shape no other test compiles
    step = GradientStep(linear_loss(network), network, torch.optim.SGD(network.parameters(), lr=0.1), compile=True,
                        name="the update")
    for _ in range(3):
        step(torch.ones(2, 7))
        assert probes == ["probe-compiler"]
        assert "probe-compiler" not in [thread.name for thread in threading.enumerate()]
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("compiling the update: ") and err.endswith(" s\n")
    assert step.compile_seconds == pytest.approx(float(err.split(": ")[1][:-3]), abs=0.05)


@pytest.mark.compiled
@pytest.mark.slow
def test_a_compile_that_fails_goes_on_eager_with_one_line(monkeypatch, capsys):
    def failing(*arguments):
        raise RuntimeError("no C++ compiler found\nand more")

    monkeypatch.setattr(gradients, "compiled_gradients", lambda: failing)
    network = nn.Linear(3, 1)
    step = GradientStep(linear_loss(network), network, torch.optim.SGD(network.parameters(), lr=0.1), compile=True)
    before = network.weight.detach().clone()
    step(torch.ones(2, 3))
    assert capsys.readouterr().err == "cannot compile the update (RuntimeError: no C++ compiler found); training eager\n"
    assert step.compiled is None
    torch.testing.assert_close(network.weight, before - 0.2)  # the eager step was taken instead


@pytest.mark.compiled
@pytest.mark.slow
def test_steps_of_networks_alike_in_shape_keep_their_own_graphs():
    """Each step's graph guards only its tensors: a second network of the same shapes but another
    activation, and the same network under another clip, must get graphs of their own, not the first's."""
    x, y = torch.randn(32, 3), torch.randn(32, 1)

    def trained(activation, compile, max_grad_norm=0.5):
        torch.manual_seed(1)
        network = nn.Sequential(nn.Linear(3, 8), activation(), nn.Linear(8, 1))
        step = GradientStep(lambda x, y: (((network(x) - y) ** 2).mean(), {}), network,
                            torch.optim.SGD(network.parameters(), lr=0.1), max_grad_norm, compile=compile)
        for _ in range(3):
            step(x, y)
        assert step.compiles == int(compile)
        return torch.cat([p.detach().flatten() for p in network.parameters()])

    for activation, max_grad_norm in ((nn.Tanh, 0.5), (nn.ReLU, 0.5), (nn.ReLU, 0.05)):
        torch.testing.assert_close(trained(activation, True, max_grad_norm), trained(activation, False, max_grad_norm),
                                   atol=1e-6, rtol=1e-5)
    assert not torch.allclose(trained(nn.Tanh, True), trained(nn.ReLU, True), atol=1e-3)


@pytest.mark.compiled
@pytest.mark.slow
def test_the_compiled_tanh_is_torch_tanh_within_float_rounding():
    """The CPU graphs compute tanh as 2 / (1 + exp(-2x)) - 1 (gradients.CPU_OPTIONS): within 2e-7 of
    torch.tanh everywhere, exactly +/-1 far out, and no NaN where exp overflows."""
    x = torch.cat([torch.linspace(-12, 12, 200_001), torch.tensor([-1e4, -100.0, 100.0, 1e4])])
    compiled = torch.compile(torch.tanh, backend=gradients.count_and_compile)(x)
    assert torch.isfinite(compiled).all()
    assert (compiled - torch.tanh(x)).abs().max().item() < 2e-7
    assert compiled[-4:].tolist() == [-1.0, -1.0, 1.0, 1.0]


def test_torch_compile_switched_off_runs_the_same_gradient_uncompiled():
    """TORCH_COMPILE_DISABLE=1 (as torch reads it) or dynamo's own switch: the step's graph function runs as
    written, torch.func's gradient of the same loss. (torch's own patch of its config: pytest's monkeypatch
    would delete the setting on undo, which hides it from every later test in the process.)"""
    with torch._dynamo.config.patch(disable=True):
        assert gradients.compile_disabled()
        assert not hasattr(gradients.compiled_gradients(), "_torchdynamo_orig_callable")
        network = nn.Linear(3, 1)
        with torch.no_grad():
            network.weight.copy_(torch.tensor([[1.0, 2.0, 3.0]]))
            network.bias.fill_(0.5)
        step = GradientStep(linear_loss(network), network, torch.optim.SGD(network.parameters(), lr=0.1), compile=True)
        step(torch.ones(2, 3))
        assert step.compiles == 0 and step.eager_graph
        torch.testing.assert_close(network.weight, torch.tensor([[0.8, 1.8, 2.8]]))  # minus lr x the rows' sum
    with torch._dynamo.config.patch(disable=False):
        assert not gradients.compile_disabled()
        assert hasattr(gradients.compiled_gradients(), "_torchdynamo_orig_callable")
    assert torch._dynamo.config.disable is False  # as conftest.py left it for this process


@pytest.mark.slow
def test_the_compilers_probe_imports_nothing_in_its_thread():
    # two threads importing at once can hand one a half-initialised module (setuptools' distutils shim is one
    # the probe pulls in): the compile that then fails sends the run eager. A fresh process, where none is loaded
    probe = ("import sys, torch._dynamo; from cleanrl_style.plumbing import gradients; gradients.import_compiler(); "
             "before = set(sys.modules); gradients.probe_compiler(); print(sorted(set(sys.modules) - before))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.slow
def test_without_dynamo_loaded_the_environment_switches_compile_off_and_asking_loads_nothing():
    # dynamo costs a process about a second to load; an eager run, --help or a refused flag need not
    probe = ("import sys; from cleanrl_style.plumbing import gradients; "
             "print(gradients.compile_disabled(), 'torch._dynamo' in sys.modules)")
    for value, expected in (("1", "True False"), ("0", "False False")):
        out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True,
                             env={**os.environ, "TORCH_COMPILE_DISABLE": value}).stdout
        assert out.split() == expected.split()
