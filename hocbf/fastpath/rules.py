"""The scalar rules of aten ops: the table `HANDLERS` and the helpers each rule is written with.

A rule takes the op's arguments as numpy object arrays of scalars (float constants or `Var`s)
and returns the result the same way, recording arithmetic elementwise into the active `Program`.
`rules_math`, `rules_shape` and `rules_reduce` fill the table; `interpret.run_graph` reads it.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from .program import Program, TraceError, Var

Handler = Callable[..., Any]
HANDLERS: dict[str, Handler] = {}
_prog: list[Program] = []
#: the graph node whose rule runs (set by `interpret.run_graph`: a rule that needs its arguments' strides reads them)
current_node: list[Any] = []


def _emit(op: str) -> Callable[..., Any]:
    return lambda *args: _prog[-1].emit(op, *args)


def arr(x: Any) -> np.ndarray:
    """``x`` (an array, a `Var`, a number) as an ndarray."""
    if isinstance(x, np.ndarray):
        return x
    if isinstance(x, torch.Tensor):
        return _constant(x)
    if isinstance(x, _NoIndices):
        raise TraceError("argmax/argmin indices (data-dependent)")
    return np.asarray(x, dtype=object if isinstance(x, Var) else None)


def _obj(x: Any) -> np.ndarray:
    return arr(x).astype(object)


def _constant(t: Any) -> np.ndarray:
    if not isinstance(t, torch.Tensor):
        raise TraceError(f"a {type(t).__name__} in the graph (random numbers, an opaque object)")
    if t.is_complex():
        raise TraceError("complex tensors are not supported")
    return np.asarray(t.detach().cpu().tolist(), dtype=bool if t.dtype == torch.bool else
                      (np.int64 if not t.is_floating_point() else np.float64)).reshape(tuple(t.shape))


def _ufunc(op: str, nin: int) -> Callable[..., np.ndarray]:
    fn = np.frompyfunc(_emit(op), nin, 1)
    return lambda *args: _obj(fn(*[arr(a) for a in args]))


def _register(*names: str) -> Callable[[Handler], Handler]:
    def deco(fn: Handler) -> Handler:
        for name in names:
            HANDLERS[name] = fn
        return fn
    return deco


def _elementwise(names: Sequence[str], op: str, nin: int) -> None:
    fn = _ufunc(op, nin)
    for name in names:
        HANDLERS[name] = lambda *args, _fn=fn, _n=nin, **kw: _fn(*args[:_n])


_add, _sub, _mul, _div = _ufunc("add", 2), _ufunc("sub", 2), _ufunc("mul", 2), _ufunc("div", 2)
_max2, _min2, _where3 = _ufunc("max", 2), _ufunc("min", 2), _ufunc("where", 3)


def _dim(d: int, ndim: int) -> int:
    return d + ndim if d < 0 else d

def _slicer(ndim: int, dim: int, sl: Any) -> tuple:
    return (slice(None),) * _dim(dim, ndim) + (sl,)

def _full(shape: Sequence[int], value: Any) -> np.ndarray:
    out = np.empty(tuple(int(s) for s in shape), dtype=object)
    out[...] = value.item() if isinstance(value, np.ndarray) else value
    return out

class _NoIndices:
    """The indices of ``max.dim``/``min.dim``: data-dependent, so any use is refused."""


