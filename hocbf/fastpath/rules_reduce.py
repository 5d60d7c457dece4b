"""Scalar rules of aten reductions and linear algebra (sums, extrema, norms, matrix products)."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from .rules import HANDLERS, _add, _dim, _emit, _mul, _NoIndices, _obj, _register, _slicer, _ufunc, arr
from .program import TraceError

# reductions and linear algebra ----------------------------------------------------------------

def _axes(a: np.ndarray, dim: Any) -> tuple[int, ...]:
    if dim is None or (isinstance(dim, (list, tuple)) and len(dim) == 0):
        return tuple(range(a.ndim))
    dims = [dim] if isinstance(dim, int) else dim
    return tuple(sorted({_dim(d, a.ndim) for d in dims}))


def _reduce(a: Any, dim: Any, keepdim: bool, op: str) -> np.ndarray:
    a = _obj(a)
    axes = _axes(a, dim)
    if a.ndim == 0:
        return a
    fn = np.frompyfunc(_emit(op), 2, 1)
    out = a
    for ax in sorted(axes, reverse=True):
        if out.shape[ax] == 0:
            raise TraceError("reduction over an empty dimension")
        out = _obj(fn.reduce(out, axis=ax))
        if keepdim:
            out = np.expand_dims(out, ax)
    return out


@_register("sum")
def _h_sum(a, dim=None, keepdim=False, **kw):
    return _reduce(a, dim, keepdim, "add")


@_register("mean")
def _h_mean(a, dim=None, keepdim=False, **kw):
    a = arr(a)
    count = math.prod(a.shape[d] for d in _axes(a, dim))
    return _div(_reduce(a, dim, keepdim, "add"), float(count))


@_register("prod")
def _h_prod(a, dim=None, keepdim=False, **kw):
    return _reduce(a, dim, keepdim, "mul")


@_register("amax", "max")
def _h_amax(a, dim=None, keepdim=False):
    return _reduce(a, dim, keepdim, "max")


@_register("amin", "min")
def _h_amin(a, dim=None, keepdim=False):
    return _reduce(a, dim, keepdim, "min")


@_register("max.dim")
def _h_max_dim(a, dim, keepdim=False):
    return _reduce(a, dim, keepdim, "max"), _NoIndices()


@_register("min.dim")
def _h_min_dim(a, dim, keepdim=False):
    return _reduce(a, dim, keepdim, "min"), _NoIndices()


@_register("all")
def _h_all(a, dim=None, keepdim=False):
    return _reduce(_ufunc("ne", 2)(a, 0.0), dim, keepdim, "and")


@_register("any")
def _h_any(a, dim=None, keepdim=False):
    return _reduce(_ufunc("ne", 2)(a, 0.0), dim, keepdim, "or")


@_register("cumsum")
def _h_cumsum(a, dim, **kw):
    a = _obj(a)
    d = _dim(dim, a.ndim)
    out = a.copy()
    for i in range(1, a.shape[d]):
        out[_slicer(a.ndim, d, i)] = _add(out[_slicer(a.ndim, d, i - 1)], a[_slicer(a.ndim, d, i)])
    return out


@_register("linalg_vector_norm")
def _h_norm(a, ord=2, dim=None, keepdim=False, **kw):
    if ord != 2:
        raise TraceError(f"vector norm of order {ord}")
    return _ufunc("sqrt", 1)(_reduce(_mul(a, a), dim, keepdim, "add"))


def _matmul(a: Any, b: Any) -> np.ndarray:
    a, b = _obj(a), _obj(b)
    if a.ndim == 1 and b.ndim == 1:
        return _reduce(_mul(a, b), None, False, "add")
    squeeze_a, squeeze_b = a.ndim == 1, b.ndim == 1
    a = a[None, :] if squeeze_a else a
    b = b[:, None] if squeeze_b else b
    prod = _mul(a[..., :, :, None], b[..., None, :, :])  # (..., i, k, j)
    out = _reduce(prod, -2, False, "add")
    if squeeze_a:
        out = out[..., 0, :]
    if squeeze_b:
        out = out[..., 0]
    return out


for _name in ("mm", "bmm", "matmul", "mv", "dot", "vdot", "inner"):
    HANDLERS[_name] = lambda a, b, *args, **kw: _matmul(a, b)


@_register("addmm", "addmv", "baddbmm", "addbmm")
def _h_addmm(c, a, b, beta=1, alpha=1):
    prod = _matmul(a, b)
    return _add(_mul(c, beta) if beta != 1 else c, _mul(prod, alpha) if alpha != 1 else prod)
