"""Run an aten graph (from ``make_fx``) on numpy object arrays of scalars, recording a `Program`.

Every tensor of the graph becomes an array of its static shape whose entries are float
constants or `Var`s; shape ops are numpy's, arithmetic is recorded elementwise. An op without a
handler raises `TraceError` naming it (the caller may retrace with its decomposition).
"""
from __future__ import annotations

import math
import operator
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import fx

from .scalar import Program, TraceError, Var, recording

Handler = Callable[..., Any]
HANDLERS: dict[str, Handler] = {}
_prog: list[Program] = []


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


for _names, _op in [(("mul", "mul_", "multiply"), "mul"),
                    (("atan2", "arctan2"), "atan2"), (("remainder",), "rem"), (("fmod",), "fmod"),
                    (("maximum", "max.other"), "max"), (("minimum", "min.other"), "min"), (("hypot",), "hypot"),
                    (("copysign",), "copysign"), (("lt", "less"), "lt"), (("le", "less_equal"), "le"),
                    (("gt", "greater"), "gt"), (("ge", "greater_equal"), "ge"), (("eq",), "eq"),
                    (("ne", "not_equal"), "ne"), (("logical_and", "bitwise_and"), "and"),
                    (("logical_or", "bitwise_or"), "or"), (("logical_xor", "bitwise_xor"), "xor")]:
    _elementwise(_names, _op, 2)

for _names, _op in [(("neg", "negative"), "neg"), (("abs", "absolute"), "abs"), (("sign", "sgn"), "sign"),
                    (("sqrt",), "sqrt"), (("exp",), "exp"), (("expm1",), "expm1"), (("log",), "log"),
                    (("log1p",), "log1p"), (("log2",), "log2"), (("log10",), "log10"), (("sin",), "sin"),
                    (("cos",), "cos"), (("tan",), "tan"), (("asin", "arcsin"), "asin"), (("acos", "arccos"), "acos"),
                    (("atan", "arctan"), "atan"), (("sinh",), "sinh"), (("cosh",), "cosh"), (("tanh",), "tanh"),
                    (("asinh", "arcsinh"), "asinh"), (("acosh", "arccosh"), "acosh"), (("atanh", "arctanh"), "atanh"),
                    (("erf",), "erf"), (("sigmoid",), "sigmoid"), (("floor",), "floor"), (("ceil",), "ceil"),
                    (("trunc", "fix"), "trunc"), (("round",), "round"), (("logical_not", "bitwise_not"), "not"),
                    (("isfinite",), "isfinite"), (("isnan",), "isnan")]:
    _elementwise(_names, _op, 1)

_add, _sub, _mul, _div = _ufunc("add", 2), _ufunc("sub", 2), _ufunc("mul", 2), _ufunc("div", 2)
_max2, _min2, _where3 = _ufunc("max", 2), _ufunc("min", 2), _ufunc("where", 3)


@_register("add", "add_")
def _h_add(a, b, alpha=1):
    return _add(a, _mul(b, alpha) if alpha != 1 else b)


@_register("sub", "sub_")
def _h_sub(a, b, alpha=1):
    return _sub(a, _mul(b, alpha) if alpha != 1 else b)


@_register("rsub")
def _h_rsub(a, b, alpha=1):
    return _sub(b, _mul(a, alpha) if alpha != 1 else a)


@_register("div", "div_", "true_divide", "divide")
def _h_div(a, b, rounding_mode=None):
    q = _div(a, b)
    if rounding_mode == "trunc":
        return _ufunc("trunc", 1)(q)
    if rounding_mode == "floor":
        return _ufunc("floor", 1)(q)
    return q


@_register("floor_divide")
def _h_floordiv(a, b):
    return _ufunc("floor", 1)(_div(a, b))


@_register("pow", "float_power")
def _h_pow(a, b):
    return _ufunc("pow", 2)(a, b)


@_register("rsqrt")
def _h_rsqrt(a):
    return _div(1.0, _ufunc("sqrt", 1)(a))


@_register("reciprocal")
def _h_reciprocal(a):
    return _div(1.0, a)


@_register("square")
def _h_square(a):
    return _mul(a, a)


@_register("relu")
def _h_relu(a):
    return _max2(a, 0.0)


@_register("frac")
def _h_frac(a):
    return _sub(a, _ufunc("trunc", 1)(a))


@_register("positive")
def _h_positive(a):
    return arr(a)


@_register("clamp", "clip")
def _h_clamp(a, min=None, max=None):
    out = arr(a)
    if min is not None:
        out = _max2(out, min)
    if max is not None:
        out = _min2(out, max)
    return out


@_register("clamp_min")
def _h_clamp_min(a, m):
    return _max2(a, m)


@_register("clamp_max")
def _h_clamp_max(a, m):
    return _min2(a, m)


@_register("where")
def _h_where(c, a, b):
    return _where3(c, a, b)


@_register("masked_fill")
def _h_masked_fill(a, mask, value):
    return _where3(mask, value, a)


@_register("tanh_backward")
def _h_tanh_backward(g, y):
    return _mul(g, _sub(1.0, _mul(y, y)))


@_register("sigmoid_backward")
def _h_sigmoid_backward(g, y):
    return _mul(g, _mul(y, _sub(1.0, y)))


@_register("threshold_backward")
def _h_threshold_backward(g, x, threshold):
    return _where3(_ufunc("le", 2)(x, threshold), 0.0, g)


# creation -------------------------------------------------------------------------------------

def _full(shape: Sequence[int], value: Any) -> np.ndarray:
    out = np.empty(tuple(int(s) for s in shape), dtype=object)
    out[...] = value.item() if isinstance(value, np.ndarray) else value
    return out


@_register("zeros", "new_zeros", "empty", "new_empty", "_efficientzerotensor", "empty_strided", "new_empty_strided")
def _h_zeros(*args, **kw):
    shape = args[1] if len(args) > 1 and isinstance(args[0], np.ndarray) else args[0]
    return _full(shape, 0.0)


@_register("ones", "new_ones")
def _h_ones(*args, **kw):
    shape = args[1] if len(args) > 1 and isinstance(args[0], np.ndarray) else args[0]
    return _full(shape, 1.0)


@_register("full")
def _h_full(shape, value, **kw):
    return _full(shape, value)


@_register("new_full")
def _h_new_full(a, shape, value, **kw):
    return _full(shape, value)


@_register("zeros_like", "empty_like")
def _h_zeros_like(a, **kw):
    return _full(arr(a).shape, 0.0)


@_register("ones_like")
def _h_ones_like(a, **kw):
    return _full(arr(a).shape, 1.0)


@_register("full_like")
def _h_full_like(a, value, **kw):
    return _full(arr(a).shape, value)


@_register("fill")
def _h_fill(a, value):
    return _full(arr(a).shape, arr(value).item() if isinstance(value, np.ndarray) else value)


@_register("scalar_tensor")
def _h_scalar_tensor(value, **kw):
    return _full((), value)


@_register("arange")
def _h_arange(*args, **kw):
    nums = [a for a in args if not isinstance(a, (torch.dtype, torch.device, torch.layout))]
    return np.arange(*nums)


@_register("eye")
def _h_eye(n, m=None, **kw):
    return np.eye(n, n if m is None else m)


@_register("clone", "alias", "detach", "contiguous", "lift_fresh_copy", "lift_fresh", "alias_copy", "detach_copy",
           "_to_copy", "to", "_conj", "resolve_conj", "resolve_neg")
def _h_identity(a, *args, **kw):
    return arr(a)


@_register("copy", "copy_")
def _h_copy(a, src, *args, **kw):
    return np.broadcast_to(arr(src), arr(a).shape)


# shape ----------------------------------------------------------------------------------------

def _dim(d: int, ndim: int) -> int:
    return d + ndim if d < 0 else d


@_register("view", "_unsafe_view", "reshape", "view_copy", "_reshape_alias", "_reshape_alias_copy")
def _h_view(a, shape, *args):
    return np.reshape(arr(a), tuple(shape))


@_register("expand", "expand_copy")
def _h_expand(a, sizes, *args, **kw):
    a = arr(a)
    lead = len(sizes) - a.ndim
    shape = [a.shape[i - lead] if s == -1 else s for i, s in enumerate(sizes)]
    return np.broadcast_to(a, tuple(shape))


@_register("unsqueeze", "unsqueeze_copy")
def _h_unsqueeze(a, dim):
    a = arr(a)
    return np.expand_dims(a, _dim(dim, a.ndim + 1))


@_register("squeeze", "squeeze_copy")
def _h_squeeze(a, dim=None):
    a = arr(a)
    dims = range(a.ndim) if dim is None else ([dim] if isinstance(dim, int) else dim)
    axes = tuple(d for d in (_dim(d, a.ndim) for d in dims) if a.ndim and a.shape[d] == 1)
    return np.squeeze(a, axis=axes) if axes else a


@_register("permute", "permute_copy")
def _h_permute(a, dims):
    a = arr(a)
    return np.transpose(a, [_dim(d, a.ndim) for d in dims])


@_register("transpose", "transpose_copy", "swapaxes", "swapdims")
def _h_transpose(a, d0, d1):
    return np.swapaxes(arr(a), d0, d1)


@_register("t", "t_copy")
def _h_t(a):
    a = arr(a)
    return a.T if a.ndim == 2 else a


@_register("movedim", "moveaxis")
def _h_movedim(a, src, dst):
    return np.moveaxis(arr(a), src, dst)


@_register("select", "select_copy")
def _h_select(a, dim, index):
    a = arr(a)
    return arr(np.take(a, index, axis=_dim(dim, a.ndim)))


def _slicer(ndim: int, dim: int, sl: Any) -> tuple:
    return (slice(None),) * _dim(dim, ndim) + (sl,)


@_register("slice", "slice_copy")
def _h_slice(a, dim=0, start=None, end=None, step=1):
    a = arr(a)
    return a[_slicer(a.ndim, dim, slice(start, end, step))]


@_register("narrow", "narrow_copy")
def _h_narrow(a, dim, start, length):
    return _h_slice(a, dim, start, start + length)


@_register("unbind", "unbind_copy")
def _h_unbind(a, dim=0):
    a = arr(a)
    d = _dim(dim, a.ndim)
    return [arr(np.take(a, i, axis=d)) for i in range(a.shape[d])]


@_register("split", "split_copy")
def _h_split(a, size, dim=0):
    a = arr(a)
    if isinstance(size, (list, tuple)):
        return _h_split_with_sizes(a, size, dim)
    n = a.shape[_dim(dim, a.ndim)]
    return [_h_slice(a, dim, i, i + size) for i in range(0, n, size)]


@_register("split_with_sizes", "split_with_sizes_copy")
def _h_split_with_sizes(a, sizes, dim=0):
    out, start = [], 0
    for s in sizes:
        out.append(_h_slice(a, dim, start, start + s))
        start += s
    return out


@_register("cat", "concat", "concatenate")
def _h_cat(tensors, dim=0):
    parts = [_obj(t) for t in tensors if not (arr(t).ndim == 1 and arr(t).shape[0] == 0)]
    return np.concatenate(parts, axis=_dim(dim, parts[0].ndim))


@_register("stack")
def _h_stack(tensors, dim=0):
    parts = [_obj(t) for t in tensors]
    return np.stack(parts, axis=_dim(dim, parts[0].ndim + 1))


@_register("flip")
def _h_flip(a, dims):
    return np.flip(arr(a), axis=tuple(dims))


@_register("roll")
def _h_roll(a, shifts, dims=()):
    return np.roll(arr(a), shifts, axis=tuple(dims) if dims else None)


@_register("repeat")
def _h_repeat(a, repeats):
    return np.tile(arr(a), tuple(repeats))


@_register("diagonal", "diagonal_copy")
def _h_diagonal(a, offset=0, dim1=0, dim2=1):
    return np.diagonal(arr(a), offset, dim1, dim2)


@_register("diag_embed")
def _h_diag_embed(a, offset=0, dim1=-2, dim2=-1):
    a = arr(a)
    if (offset, dim1, dim2) != (0, -2, -1):
        raise TraceError("diag_embed with non-default dims")
    n = a.shape[-1]
    out = _full((*a.shape, n), 0.0)
    for i in range(n):
        out[..., i, i] = a[..., i]
    return out


def _index_array(i: Any) -> Any:
    if i is None:
        return slice(None)
    a = arr(i)
    if a.dtype == object:
        raise TraceError("indexing with a computed (data-dependent) index")
    return a


@_register("index", "_unsafe_index")
def _h_index(a, indices):
    return arr(arr(a)[tuple(_index_array(i) for i in indices)])


@_register("index_put", "index_put_", "_unsafe_index_put")
def _h_index_put(a, indices, values, accumulate=False):
    out = _obj(a).copy()
    key = tuple(_index_array(i) for i in indices)
    if accumulate:
        np.add.at(out, key, _obj(values))
    else:
        out[key] = _obj(values)
    return out


@_register("index_select")
def _h_index_select(a, dim, index):
    a = arr(a)
    return np.take(a, _index_array(index), axis=_dim(dim, a.ndim))


@_register("gather")
def _h_gather(a, dim, index, sparse_grad=False):
    a = arr(a)
    return np.take_along_axis(a, _index_array(index), axis=_dim(dim, a.ndim))


@_register("select_backward")
def _h_select_backward(g, sizes, dim, index):
    out = _full(sizes, 0.0)
    out[_slicer(len(sizes), dim, index)] = arr(g)
    return out


@_register("slice_backward")
def _h_slice_backward(g, sizes, dim, start, end, step):
    out = _full(sizes, 0.0)
    out[_slicer(len(sizes), dim, slice(start, end, step))] = arr(g)
    return out


@_register("select_scatter")
def _h_select_scatter(a, src, dim, index):
    out = _obj(a).copy()
    out[_slicer(out.ndim, dim, index)] = arr(src)
    return out


@_register("slice_scatter")
def _h_slice_scatter(a, src, dim=0, start=None, end=None, step=1):
    out = _obj(a).copy()
    out[_slicer(out.ndim, dim, slice(start, end, step))] = arr(src)
    return out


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


class _NoIndices:
    """The indices of ``max.dim``/``min.dim``: data-dependent, so any use is refused."""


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
        value = _handler(node.target)(*args, **kwargs)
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
