"""Run an aten graph (from ``make_fx``) on numpy object arrays of scalars, recording a `Program`.

Every tensor of the graph becomes an array of its static shape whose entries are float
constants or `Var`s; each node runs the scalar rule of its op (`rules.HANDLERS`, filled by
`rules_math`, `rules_shape` and `rules_reduce`). An op without a rule raises `UnsupportedOp`
naming it (the caller may retrace with its decomposition).
"""
from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import fx

from . import rules_math, rules_reduce, rules_shape  # noqa: F401 - they fill HANDLERS
from .rules import HANDLERS, Handler, _constant, _obj, _prog, _ufunc, current_node
from .program import Program, TraceError, recording

# the graph ------------------------------------------------------------------------------------

def _handler(target: Any) -> Handler:
    if target is operator.getitem:
        return lambda seq, i: seq[i]
    if not isinstance(target, torch._ops.OpOverload):
        raise TraceError(f"unsupported call {target}")
    packet = target._schema.name.split("::")[-1]
    full = f"{packet}.{target._overloadname}"
    found = HANDLERS.get(full) or HANDLERS.get(packet)
    if found is None:
        raise UnsupportedOp(target)
    return found


class UnsupportedOp(TraceError):
    """An aten op without a handler; ``op`` is the overload."""

    def __init__(self, op: Any) -> None:
        super().__init__(f"the fast path has no scalar rule for {op}")
        self.op = op


def _check(node: fx.Node, value: Any) -> None:
    """The handler's shape against the one torch traced (a mismatch is a bug to report)."""
    meta = node.meta.get("val")
    if isinstance(meta, torch.Tensor) and isinstance(value, np.ndarray) and tuple(meta.shape) != value.shape:
        raise TraceError(f"internal: {node.target} gave shape {value.shape}, torch {tuple(meta.shape)}")


def run_graph(gm: fx.GraphModule, inputs: Sequence[np.ndarray], program: Program) -> list[np.ndarray]:
    """The graph's outputs (a flat sequence of tensors) as object arrays, recording into ``program``."""
    env: dict[fx.Node, Any] = {}
    placeholders = [n for n in gm.graph.nodes if n.op == "placeholder"]
    if len(placeholders) != len(inputs):
        raise TraceError(f"graph takes {len(placeholders)} inputs, got {len(inputs)}")
    env.update(zip(placeholders, inputs))
    output = next(n for n in gm.graph.nodes if n.op == "output")
    needed: set[fx.Node] = set()
    stack = list(output.all_input_nodes)
    while stack:
        node = stack.pop()
        if node not in needed:
            needed.add(node)
            stack.extend(node.all_input_nodes)
    _prog.append(program)
    try:
        with recording(program):
            for node in gm.graph.nodes:
                if node not in needed or node.op == "placeholder":
                    continue
                try:
                    _run_node(gm, node, env)
                except TraceError:
                    raise
                except Exception as exc:  # a handler that met a case it does not cover: refuse, never guess
                    raise TraceError(f"no scalar rule for {node.target} here ({type(exc).__name__}: {exc})") from exc
            outs = output.args[0]
            outs = outs if isinstance(outs, (list, tuple)) else [outs]
            return [_obj(env[n]) for n in outs]
    finally:
        _prog.pop()


def _run_node(gm: fx.GraphModule, node: fx.Node, env: dict[fx.Node, Any]) -> None:
    """Evaluate one node into ``env``."""
    if node.op == "get_attr":
        env[node] = _constant(getattr(gm, node.target))
    elif node.op == "call_function":
        args = fx.node.map_arg(node.args, lambda n: env[n])
        kwargs = fx.node.map_arg(node.kwargs, lambda n: env[n])
        kwargs = {k: v for k, v in kwargs.items()
                  if k not in ("dtype", "layout", "device", "pin_memory", "memory_format", "non_blocking",
                               "requires_grad")}
        current_node.append(node)
        try:
            value = _handler(node.target)(*args, **kwargs)
        finally:
            current_node.pop()
        _check(node, value)
        env[node] = _cast(node, value)
    else:
        raise TraceError(f"unsupported graph node {node.op} {node.target}")


def _cast(node: fx.Node, value: Any) -> Any:
    """Bool/integer results of float ops (``_to_copy`` and friends) as torch would convert them."""
    meta = node.meta.get("val")
    if not isinstance(meta, torch.Tensor) or not isinstance(value, np.ndarray) or value.dtype != object:
        return value
    if "_to_copy" not in str(node.target):
        return value
    if meta.dtype == torch.bool:
        return _ufunc("ne", 2)(value, 0.0)
    if not meta.dtype.is_floating_point:
        return _ufunc("trunc", 1)(value)
    return value
