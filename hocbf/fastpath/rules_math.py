"""Scalar rules of elementwise aten ops (arithmetic, comparisons, activations) and of tensor creation."""
from __future__ import annotations

import numpy as np
import torch

from .rules import _add, _div, _elementwise, _full, _max2, _min2, _mul, _register, _sub, _ufunc, _where3, arr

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
