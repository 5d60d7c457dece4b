"""`recompute`: a function whose autograd graph is not kept, but rebuilt in the backward pass (checkpointing).

`torch.utils.checkpoint` (non-reentrant) drops a function's saved tensors through saved-tensor hooks, and
`torch.func` transforms refuse to run under those hooks: the filter's jets (`hocbf.jet`) are `torch.func`, so it
cannot checkpoint a rollout through a filter. Its reentrant variant runs, but gives no gradient to a tensor the
function closes over when the caller uses `torch.autograd.grad` (a filter's run-time parameters, a policy's
weights). `recompute` runs the function once with autograd on, finds the leaves that require grad in its graph,
drops the graph, and hands the inputs and those leaves to `_Recompute`, which runs the function again in the
backward pass (same inputs, same random state) and differentiates it with respect to both.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


#: ``run(*inputs) → (float outputs, other outputs)``: what `recompute` runs (a segment of a rollout)
Segment = Callable[..., tuple[tuple[Tensor | None, ...], tuple]]


def recompute(run: Segment, *inputs: Tensor) -> tuple[tuple[Tensor | None, ...], tuple]:
    """``run(*inputs) → (floats, other)`` whose graph autograd does not keep: ``floats`` (tensors or ``None``)
    carry the gradient, computed again in the backward pass; ``other`` is passed on as it is.

    The gradient reaches ``inputs`` and every leaf that requires grad in ``run``'s graph (the tensors it closes
    over), and through a leaf what was computed from it before the call (``K = softplus(raw)`` reaches ``raw``);
    ``run`` must give the same outputs when run again (torch's random state is replayed on the inputs' devices).
    """
    rng = random_state(inputs)
    with torch.enable_grad():
        leaves_in = [v.detach().requires_grad_(v.requires_grad) for v in inputs]
        floats, other = run(*leaves_in)
        live = [i for i, v in enumerate(floats) if v is not None and v.requires_grad]
        if not live:
            return floats, other
        closure = graph_leaves([floats[i] for i in live], exclude=leaves_in)
    kept = tuple(v.detach() if v is not None else None for v in floats)
    out = _Recompute.apply(_Replay(run, rng, live, [kept[i] for i in live], len(inputs)), *inputs, *closure)
    floats = list(kept)
    for i, v in zip(live, out):
        floats[i] = v
    return tuple(floats), other


def graph_leaves(outputs: Sequence[Tensor], exclude: Sequence[Tensor] = ()) -> list[Tensor]:
    """The leaf tensors that require grad and that ``outputs`` depend on (their graph's `AccumulateGrad`
    nodes), in a fixed order, less ``exclude``."""
    skip = {id(v) for v in exclude}
    seen, found, todo = set(), {}, [v.grad_fn for v in outputs if v.grad_fn is not None]
    while todo:
        node = todo.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        leaf = getattr(node, "variable", None)
        if leaf is not None and id(leaf) not in skip:
            found.setdefault(id(leaf), leaf)
        todo += [nxt for nxt, _ in node.next_functions]
    return list(found.values())


#: torch's CPU random state and that of each CUDA device a segment's inputs are on
RandomState = tuple[Tensor, dict[torch.device, Tensor]]


def random_state(inputs: Sequence[Tensor]) -> RandomState:
    """torch's random state where ``inputs`` live: the CPU's and their CUDA devices'."""
    cuda = {v.device for v in inputs if v.is_cuda}
    return torch.get_rng_state(), {d: torch.cuda.get_rng_state(d) for d in cuda}


def set_random_state(state: RandomState) -> None:
    """Restore a `random_state` (a segment run again draws the same numbers)."""
    torch.set_rng_state(state[0])
    for device, cuda in state[1].items():
        torch.cuda.set_rng_state(cuda, device)


@dataclass
class _Replay:
    """What `_Recompute` needs to run a segment again: ``run``, the random state before it, the indices of its
    float outputs that carry a gradient, those outputs (computed once) and how many inputs ``run`` takes."""

    run: Segment
    rng: RandomState
    live: list[int]
    outputs: list[Tensor]
    n_inputs: int


class _Recompute(torch.autograd.Function):
    """Outputs computed once (``replay.outputs``), differentiated by running ``replay.run`` again: the graph keeps
    the inputs and the leaves only."""

    @staticmethod
    def forward(ctx, replay: _Replay, *tensors: Tensor) -> tuple[Tensor, ...]:
        outputs, replay.outputs = replay.outputs, []  # the graph keeps the inputs only
        ctx.replay = replay
        ctx.save_for_backward(*tensors)  # the segment's inputs and the leaves it closes over
        return tuple(outputs)

    @staticmethod
    def backward(ctx, *grads: Tensor) -> tuple[Tensor | None, ...]:
        replay, tensors = ctx.replay, ctx.saved_tensors
        inputs, closure = tensors[: replay.n_inputs], tensors[replay.n_inputs:]
        with torch.random.fork_rng(devices=list(replay.rng[1])), torch.enable_grad():
            set_random_state(replay.rng)
            again = [v.detach().requires_grad_(v.requires_grad) for v in inputs]
            floats, _ = replay.run(*again)
            wrt = [v for v in (*again, *closure) if v.requires_grad]
            outs = [floats[i] for i in replay.live]
            pairs = [(o, g) for o, g in zip(outs, grads) if o.requires_grad]
            # retained: the history of a leaf before the call (softplus(raw)) is shared by every segment
            got = iter(torch.autograd.grad([o for o, _ in pairs], wrt, [g for _, g in pairs], allow_unused=True,
                                           retain_graph=True))
        return (None, *(next(got) if v.requires_grad else None for v in (*again, *closure)))
