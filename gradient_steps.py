"""Gradient steps as plain functions, so that a compiled update is one graph: the gradients by
torch.autograd.grad, clip_grad_norm_'s clipping, and Adam's update written out on torch.optim.Adam's
own state (Optimizer.step breaks a compiled graph by design). Eagerly, the step is torch's own Adam
kernel. Shared by meirl_mujoco.py and sac_expert.py."""

from __future__ import annotations

import sys

import torch

from runfiles import UsageError


class MaybeCompiled:
    """fn through torch.compile, or eagerly; a failed compilation prints one warning, goes eager."""

    def __init__(self, fn, enabled: bool):
        self.fn = fn
        self.compiled = torch.compile(fn, dynamic=False) if enabled else None

    def __call__(self, *args, **kwargs):
        if self.compiled is not None:
            try:
                return self.compiled(*args, **kwargs)
            except Exception as e:  # inductor needs a C++ compiler; any failure falls back
                print(f"warning: torch.compile failed for {self.fn.__name__} ({type(e).__name__}); "
                      "running eagerly", file=sys.stderr)
                self.compiled = None
        return self.fn(*args, **kwargs)


def configure_compiler() -> None:
    """What compiled steps need: torch.autograd.grad traced into the graph, and eager's random
    streams (so a compiled run draws the same numbers as an eager one)."""
    import torch._dynamo.config
    import torch._inductor.config

    torch._dynamo.config.trace_autograd_ops = True
    torch._inductor.config.fallback_random = True


def make_adam(params, lr: float, fused: bool = True) -> torch.optim.Adam:
    """torch.optim.Adam (params: tensors or param groups), by default fused (one kernel per step,
    not a dozen per tensor), its state made up front so that adam_step can update it in a graph."""
    opt = torch.optim.Adam(params, lr=lr, fused=fused)
    for p in (p for group in opt.param_groups for p in group["params"]):
        opt.state[p] = {"step": torch.zeros((), device=p.device), "exp_avg": torch.zeros_like(p),
                        "exp_avg_sq": torch.zeros_like(p)}
    return opt


def clip_grads(grads, max_norm: float):
    """clip_grad_norm_'s rescaling of a list of gradients to a total norm of at most max_norm."""
    norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
    return [g * (max_norm / (norm + 1e-6)).clamp(max=1.0) for g in grads]


def adam_step(opt: torch.optim.Adam, grads) -> None:
    """torch.optim.Adam's update (no weight decay, no amsgrad) of opt's parameters and state from
    the given gradients, one parameter at a time, as a compiled graph traces it."""
    grads = iter(grads)
    with torch.no_grad():
        for group in opt.param_groups:
            b1, b2 = group["betas"]
            for p in group["params"]:
                g, st = next(grads), opt.state[p]
                st["step"] += 1
                t = st["step"].double()  # bias corrections in double precision, as torch's
                st["exp_avg"].lerp_(g, 1 - b1)
                st["exp_avg_sq"].mul_(b2).addcmul_(g, g, value=1 - b2)
                denom = (st["exp_avg_sq"].sqrt() / (1 - b2 ** t).sqrt()).add_(group["eps"])
                p.sub_(st["exp_avg"] / denom * (group["lr"] / (1 - b1 ** t)))


def gradient_step(opt: torch.optim.Adam, loss, max_grad_norm: float | None = None) -> None:
    """One Adam step on loss for opt's parameters, their gradient norm clipped to max_grad_norm."""
    params = [p for group in opt.param_groups for p in group["params"]]
    grads = torch.autograd.grad(loss, params)
    if max_grad_norm is not None:
        grads = clip_grads(grads, max_grad_norm)
    if torch.compiler.is_compiling():
        adam_step(opt, grads)  # traced into the step's graph
        return
    for p, g in zip(params, grads):
        p.grad = g
    opt.step()


def run_device(args) -> torch.device:
    """--device as a torch.device; cuda on a machine without one is a usage error."""
    cuda = torch.cuda.is_available()
    if args.device == "cuda" and not cuda:
        raise UsageError("--device cuda but no CUDA device is available; use --device cpu or auto")
    return torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and cuda)
                        else "cpu")


def compiled_steps(enabled: bool, **fns):
    """The named step functions, each run through torch.compile whole with --compile (forward,
    gradients, clipping and Adam in one graph), else eagerly; a namespace of callables."""
    import types

    if enabled:
        configure_compiler()
    return types.SimpleNamespace(**{k: MaybeCompiled(fn, enabled) for k, fn in fns.items()})
