"""Trace a batched torch function, at one state, into a straight-line scalar `Program`.

``make_fx`` records the aten ops (autodiff included) on fake tensors, so a Python branch on a
value fails the trace instead of being frozen into it; `run_graph` then scalarizes the graph.
An op without a scalar rule is decomposed by torch's own decomposition, when it has one.
"""
from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch._decomp import decomposition_table
from torch.fx.experimental.proxy_tensor import make_fx

from .interpret import UnsupportedOp, run_graph
from .program import Program, Scalar, TraceError

#: how many times an unsupported op may be replaced by its decomposition and the trace redone
MAX_RETRACES = 8


@dataclass
class Traced:
    """``outputs[name]``: the flat scalars of that output for one state, with its per-state ``shape``."""

    program: Program
    outputs: dict[str, list[Scalar]]
    shapes: dict[str, tuple[int, ...]]


def trace(fn: Callable[..., Sequence[Tensor]], inputs: dict[str, int], outputs: Sequence[str],
          program: Program | None = None) -> Traced:
    """Trace ``fn(*[(1, width) or (1,) tensors])`` (width 0 means shape ``(1,)``) into a program.

    Each input ``name`` is loaded as ``program.input(name, j)``; ``fn`` returns one tensor per
    name in ``outputs``, each with a leading batch dimension of 1.
    """
    program = program if program is not None else Program()
    examples = [torch.zeros(1, w, dtype=torch.float64) if w else torch.zeros(1, dtype=torch.float64)
                for w in inputs.values()]
    decompositions: dict = {}
    for _ in range(MAX_RETRACES):
        gm = _make_graph(fn, examples, decompositions)
        symbolic = []
        for name, w in inputs.items():
            a = np.empty((1, w) if w else (1,), dtype=object)
            for j in range(max(w, 1)):
                a[(0, j) if w else (0,)] = program.input(name, j)
            symbolic.append(a)
        try:
            values = run_graph(gm, symbolic, program)
        except UnsupportedOp as err:
            if err.op in decompositions or err.op not in decomposition_table:
                raise
            decompositions[err.op] = decomposition_table[err.op]
            continue
        if len(values) != len(outputs):
            raise TraceError(f"traced function returned {len(values)} tensors, expected {len(outputs)}")
        flat, shapes = {}, {}
        for name, v in zip(outputs, values):
            if v.ndim == 0 or v.shape[0] != 1:
                raise TraceError(f"output {name} has no batch dimension of 1 (shape {v.shape})")
            flat[name], shapes[name] = list(np.asarray(v[0], dtype=object).reshape(-1)), tuple(v.shape[1:])
        return Traced(program, flat, shapes)
    raise TraceError("too many unsupported ops")


def _make_graph(fn: Callable[..., Sequence[Tensor]], examples: list[Tensor], decompositions: dict):
    """The functional aten graph of ``fn`` on fake ``examples``."""
    from torch.func import functionalize

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return make_fx(functionalize(fn, remove="mutations_and_views"), tracing_mode="fake",
                           decomposition_table=decompositions, _allow_non_fake_inputs=True)(*examples)
        except TraceError:
            raise
        except Exception as exc:  # data-dependent control flow, .item(), numpy calls, ...
            raise TraceError(f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from exc
