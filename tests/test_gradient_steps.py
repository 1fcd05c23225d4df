"""gradient_steps: the written-out Adam and clipping against torch's own, and one compiled graph."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import gradient_steps as gs  # noqa: E402


def two_groups():
    torch.manual_seed(0)
    a, b = torch.randn(3, 4, requires_grad=True), torch.randn(5, requires_grad=True)
    return [a, b], [{"params": [a]}, {"params": [b], "lr": 3e-2}]


def loss_of(params, k):
    a, b = params
    return ((a * k).sin().sum() + (b ** 2).sum() * k) ** 2


@pytest.mark.parametrize("fused", [False, True])
def test_adam_step_is_torch_adam(fused):
    """Three steps of two param groups with their own learning rates: adam_step and clip_grads move
    the parameters and the optimiser state as clip_grad_norm_ and torch.optim.Adam do."""
    ours, ours_groups = two_groups()
    ref, ref_groups = two_groups()
    opt = gs.make_adam(ours_groups, 1e-3, fused=fused)
    ref_opt = torch.optim.Adam(ref_groups, lr=1e-3, fused=fused)
    for k in (1.0, 2.0, 3.0):
        grads = torch.autograd.grad(loss_of(ours, k), ours)
        gs.adam_step(opt, gs.clip_grads(grads, 0.5))
        ref_opt.zero_grad()
        loss_of(ref, k).backward()
        torch.nn.utils.clip_grad_norm_(ref, 0.5)
        ref_opt.step()
    for p, q in zip(ours, ref):
        torch.testing.assert_close(p, q, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(opt.state[p]["exp_avg_sq"], ref_opt.state[q]["exp_avg_sq"])
        assert float(opt.state[p]["step"]) == 3.0


def test_clip_grads_scales_only_above_the_norm():
    g = [torch.tensor([3.0, 0.0]), torch.tensor([4.0])]  # total norm 5
    assert [x.tolist() for x in gs.clip_grads(g, 10.0)] == [[3.0, 0.0], [4.0]]
    torch.testing.assert_close(gs.clip_grads(g, 1.0)[1], torch.tensor([0.8]), rtol=1e-5, atol=0)


def test_gradient_step_eager_equals_compiled_in_one_graph():
    """gradient_step eagerly (torch's Adam) and compiled (adam_step traced) agree, and the compiled
    step is one graph with no graph break."""
    import torch._dynamo

    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    gs.configure_compiler()
    eager, eager_groups = two_groups()
    comp, comp_groups = two_groups()
    opt_e, opt_c = gs.make_adam(eager_groups, 1e-3), gs.make_adam(comp_groups, 1e-3)

    def step(opt, params, k):
        gs.gradient_step(opt, loss_of(params, k), 0.5)

    compiled = torch.compile(step, dynamic=False)
    for k in (torch.tensor(1.0), torch.tensor(2.0)):  # a new float would be a new constant
        step(opt_e, eager, k)
        compiled(opt_c, comp, k)
    for p, q in zip(eager, comp):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1
    assert not torch._dynamo.utils.counters["graph_break"]
