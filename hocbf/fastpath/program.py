"""Straight-line scalar programs: an SSA builder with constant folding and CSE, emitted as C or Python.

A `Program` records one state's arithmetic as statements ``v_k = op(args)``; arguments are
earlier variables (`Var`) or float constants. `Var` overloads the arithmetic operators, so numpy
object arrays of them compute (and record) elementwise and matrix arithmetic.
"""
from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from typing import Iterator, Union

from .cbuild import c_source

Scalar = Union["Var", float, bool, int]


class TraceError(Exception):
    """The function cannot become straight-line code (an unsupported op, data-dependent control flow)."""


class Var:
    """Variable ``k`` of the active `Program`."""

    __slots__ = ("k",)

    def __init__(self, k: int) -> None:
        self.k = k

    def __add__(self, o: Scalar) -> Scalar:
        return active().emit("add", self, o)

    def __radd__(self, o: Scalar) -> Scalar:
        return active().emit("add", o, self)

    def __sub__(self, o: Scalar) -> Scalar:
        return active().emit("sub", self, o)

    def __rsub__(self, o: Scalar) -> Scalar:
        return active().emit("sub", o, self)

    def __mul__(self, o: Scalar) -> Scalar:
        return active().emit("mul", self, o)

    def __rmul__(self, o: Scalar) -> Scalar:
        return active().emit("mul", o, self)

    def __truediv__(self, o: Scalar) -> Scalar:
        return active().emit("div", self, o)

    def __rtruediv__(self, o: Scalar) -> Scalar:
        return active().emit("div", o, self)

    def __neg__(self) -> Scalar:
        return active().emit("neg", self)

    def __bool__(self) -> bool:
        raise TraceError("a Python branch on a traced value (data-dependent control flow)")

    def __repr__(self) -> str:
        return f"v{self.k}"


def _ieee(op: str, args: Sequence[float]) -> float:
    """``op(args)`` with IEEE results (inf, nan) where Python raises, via numpy's float64."""
    import numpy as np

    with np.errstate(all="ignore"):
        return float(getattr(np, NUMPY_NAMES.get(op, op))(*[np.float64(a) for a in args]))


def _remainder(a: float, b: float) -> float:
    """torch's float ``remainder``: ``fmod`` moved to the divisor's sign."""
    mod = math.fmod(a, b)
    if mod != 0 and ((b < 0) != (mod < 0)):
        mod += b
    return mod


def _maximum(a: float, b: float) -> float:
    return a if (a != a or a > b) else b if b == b else b


def _minimum(a: float, b: float) -> float:
    return a if (a != a or a < b) else b if b == b else b


def _sign(a: float) -> float:
    return a if a != a else float((a > 0) - (a < 0))


def _sigmoid(a: float) -> float:
    return 1.0 / (1.0 + math.exp(-a))


def _where(c: float, a: float, b: float) -> float:
    return a if c else b


#: op → (arity, Python fold, C expression template, Python expression template)
OPS: dict[str, tuple[int, Callable[..., float], str, str]] = {
    "add": (2, lambda a, b: a + b, "({0} + {1})", "({0} + {1})"),
    "sub": (2, lambda a, b: a - b, "({0} - {1})", "({0} - {1})"),
    "mul": (2, lambda a, b: a * b, "({0} * {1})", "({0} * {1})"),
    "div": (2, lambda a, b: a / b, "({0} / {1})", "({0} / {1})"),
    "pow": (2, math.pow, "pow({0}, {1})", "_pow({0}, {1})"),
    "atan2": (2, math.atan2, "atan2({0}, {1})", "_atan2({0}, {1})"),
    "hypot": (2, math.hypot, "hypot({0}, {1})", "_hypot({0}, {1})"),
    "fmod": (2, math.fmod, "fmod({0}, {1})", "_fmod({0}, {1})"),
    "rem": (2, _remainder, "hocbf_rem({0}, {1})", "_rem({0}, {1})"),
    "max": (2, _maximum, "hocbf_max({0}, {1})", "_max({0}, {1})"),
    "min": (2, _minimum, "hocbf_min({0}, {1})", "_min({0}, {1})"),
    "copysign": (2, math.copysign, "copysign({0}, {1})", "_copysign({0}, {1})"),
    "lt": (2, lambda a, b: float(a < b), "(double)({0} < {1})", "({0} < {1})"),
    "le": (2, lambda a, b: float(a <= b), "(double)({0} <= {1})", "({0} <= {1})"),
    "gt": (2, lambda a, b: float(a > b), "(double)({0} > {1})", "({0} > {1})"),
    "ge": (2, lambda a, b: float(a >= b), "(double)({0} >= {1})", "({0} >= {1})"),
    "eq": (2, lambda a, b: float(a == b), "(double)({0} == {1})", "({0} == {1})"),
    "ne": (2, lambda a, b: float(a != b), "(double)({0} != {1})", "({0} != {1})"),
    "and": (2, lambda a, b: float(bool(a) and bool(b)), "(double)({0} != 0 && {1} != 0)", "(bool({0}) and bool({1}))"),
    "or": (2, lambda a, b: float(bool(a) or bool(b)), "(double)({0} != 0 || {1} != 0)", "(bool({0}) or bool({1}))"),
    "xor": (2, lambda a, b: float(bool(a) != bool(b)), "(double)(({0} != 0) != ({1} != 0))", "(bool({0}) != bool({1}))"),
    "where": (3, _where, "({0} != 0 ? {1} : {2})", "({1} if {0} else {2})"),
    "neg": (1, lambda a: -a, "(-{0})", "(-{0})"),
    "not": (1, lambda a: float(not a), "(double)({0} == 0)", "(not {0})"),
    "abs": (1, abs, "fabs({0})", "abs({0})"),
    "sign": (1, _sign, "hocbf_sign({0})", "_sign({0})"),
    "sqrt": (1, math.sqrt, "sqrt({0})", "_sqrt({0})"),
    "exp": (1, math.exp, "exp({0})", "_exp({0})"),
    "expm1": (1, math.expm1, "expm1({0})", "_expm1({0})"),
    "log": (1, math.log, "log({0})", "_log({0})"),
    "log1p": (1, math.log1p, "log1p({0})", "_log1p({0})"),
    "log2": (1, math.log2, "log2({0})", "_log2({0})"),
    "log10": (1, math.log10, "log10({0})", "_log10({0})"),
    "sin": (1, math.sin, "sin({0})", "_sin({0})"),
    "cos": (1, math.cos, "cos({0})", "_cos({0})"),
    "tan": (1, math.tan, "tan({0})", "_tan({0})"),
    "asin": (1, math.asin, "asin({0})", "_asin({0})"),
    "acos": (1, math.acos, "acos({0})", "_acos({0})"),
    "atan": (1, math.atan, "atan({0})", "_atan({0})"),
    "sinh": (1, math.sinh, "sinh({0})", "_sinh({0})"),
    "cosh": (1, math.cosh, "cosh({0})", "_cosh({0})"),
    "tanh": (1, math.tanh, "tanh({0})", "_tanh({0})"),
    "asinh": (1, math.asinh, "asinh({0})", "_asinh({0})"),
    "acosh": (1, math.acosh, "acosh({0})", "_acosh({0})"),
    "atanh": (1, math.atanh, "atanh({0})", "_atanh({0})"),
    "erf": (1, math.erf, "erf({0})", "_erf({0})"),
    "sigmoid": (1, _sigmoid, "(1.0 / (1.0 + exp(-{0})))", "_sigmoid({0})"),
    "floor": (1, math.floor, "floor({0})", "_floor({0})"),
    "ceil": (1, math.ceil, "ceil({0})", "_ceil({0})"),
    "trunc": (1, math.trunc, "trunc({0})", "_trunc({0})"),
    "round": (1, round, "nearbyint({0})", "_round({0})"),
    "isfinite": (1, lambda a: float(math.isfinite(a)), "(double)isfinite({0})", "_isfinite({0})"),
    "isnan": (1, lambda a: float(math.isnan(a)), "(double)isnan({0})", "_isnan({0})"),
}
NUMPY_NAMES = {"div": "divide", "pow": "power", "atan2": "arctan2", "rem": "remainder", "asin": "arcsin",
               "acos": "arccos", "atan": "arctan", "asinh": "arcsinh", "acosh": "arccosh", "atanh": "arctanh"}


def _fold(op: str, args: Sequence[float]) -> float:
    try:
        return float(OPS[op][1](*args))
    except (ZeroDivisionError, ValueError, OverflowError):
        return _ieee(op, args)


def _is_const(a: Scalar) -> bool:
    return not isinstance(a, Var)


def _key(a: Scalar) -> tuple:
    return ("v", a.k) if isinstance(a, Var) else ("c", float(a).hex())


class Program:
    """The statements of one state's computation; ``inputs[k] = (name, column)`` for ``op == "in"``."""

    def __init__(self) -> None:
        self.stmts: list[tuple[str, tuple[Scalar, ...]]] = []
        self._memo: dict[tuple, Var] = {}

    def input(self, name: str, column: int) -> Var:
        """A load of ``name[column]`` (one state's row)."""
        return self._new("in", (name, column))  # type: ignore[arg-type]

    def emit(self, op: str, *args: Scalar) -> Scalar:
        """``op(args)``, folded when constant, simplified where exact, shared when repeated."""
        if op not in OPS:
            raise TraceError(f"no scalar op {op!r}")
        args = tuple(a if isinstance(a, Var) else float(a) for a in args)
        if all(_is_const(a) for a in args):
            return _fold(op, args)
        simple = _simplify(op, args)
        if simple is not None:
            return simple
        return self._new(op, args)

    def _new(self, op: str, args: tuple) -> Var:
        key = (op, tuple(_key(a) if not isinstance(a, str) else a for a in args))
        found = self._memo.get(key)
        if found is not None:
            return found
        var = Var(len(self.stmts))
        self.stmts.append((op, args))
        self._memo[key] = var
        return var

    def live(self, outputs: Sequence[Scalar]) -> list[int]:
        """Indices of the statements the outputs need, in order."""
        need = {o.k for o in outputs if isinstance(o, Var)}
        for k in range(len(self.stmts) - 1, -1, -1):
            if k in need:
                op, args = self.stmts[k]
                if op != "in":
                    need.update(a.k for a in args if isinstance(a, Var))
        return sorted(need)


def _simplify(op: str, args: tuple[Scalar, ...]) -> Scalar | None:
    """Exact identities only (``x·0 = 0`` assumes a finite ``x``: structural zeros of the autodiff)."""
    if op in ("add", "sub"):
        a, b = args
        if _is_const(b) and b == 0:
            return a
        if op == "add" and _is_const(a) and a == 0:
            return b
        if op == "sub" and _is_const(a) and a == 0:
            return active().emit("neg", b)
    elif op == "mul":
        a, b = args
        for c, other in ((a, b), (b, a)):
            if _is_const(c):
                if c == 0:
                    return 0.0
                if c == 1:
                    return other
                if c == -1:
                    return active().emit("neg", other)
    elif op == "div":
        a, b = args
        if _is_const(b) and b == 1:
            return a
        if _is_const(a) and a == 0:
            return 0.0
    elif op == "pow":
        a, b = args
        if _is_const(b):
            if b == 1:
                return a
            if b == 2:
                return active().emit("mul", a, a)
            if b == 0.5:
                return active().emit("sqrt", a)
            if b == 0:
                return 1.0
    elif op == "where":
        c, a, b = args
        if _is_const(c):
            return a if c else b
        if _key(a) == _key(b):
            return a
    elif op == "neg":
        (a,) = args
        if isinstance(a, Var):
            prog = active()
            inner_op, inner = prog.stmts[a.k]
            if inner_op == "neg":
                return inner[0]
    return None


_stack: list[Program] = []


def active() -> Program:
    """The program being recorded."""
    if not _stack:
        raise TraceError("no active Program")
    return _stack[-1]


@contextmanager
def recording(program: Program) -> Iterator[Program]:
    """Make ``program`` the one `Var` arithmetic records into."""
    _stack.append(program)
    try:
        yield program
    finally:
        _stack.pop()


def _fmt(a: Scalar, names: dict[int, str], lang: str) -> str:
    if isinstance(a, Var):
        return names[a.k]
    a = float(a)
    if math.isnan(a):
        return "NAN" if lang == "c" else "_nan"
    if math.isinf(a):
        inf = "INFINITY" if lang == "c" else "_inf"
        return inf if a > 0 else f"(-{inf})"
    text = repr(a)
    return f"({text})" if a < 0 else text


def emit_body(program: Program, outputs: Sequence[Scalar], lang: str, load: Callable[[str, int], str],
              prefix: str = "v") -> tuple[list[str], list[str]]:
    """Lines computing the live statements, and the expressions of ``outputs`` (``lang``: ``"c"``/``"py"``).

    A variable that divides two or more statements is inverted once, and those divide by multiplying: the chain
    rule divides by a norm again and again (``x/r``, ``ẋ/r``, ``(x·ẋ)/r``…), and a division costs several
    multiplications. A constant divisor is a product by its inverse (exact for a power of two). ``a·(1/d)`` is
    within an ulp of ``a/d``, with the same infinities and NaNs."""
    names: dict[int, str] = {}
    lines = []
    live = program.live(outputs)
    divides: dict[int, int] = {}
    for k in live:
        op, args = program.stmts[k]
        if op == "div" and isinstance(args[1], Var):
            divides[args[1].k] = divides.get(args[1].k, 0) + 1
    inverted: set[int] = set()
    for k in live:
        op, args = program.stmts[k]
        name = names[k] = f"{prefix}{k}"
        if op == "in":
            expr = load(*args)  # type: ignore[arg-type]
        elif op == "div" and _is_const(args[1]) and args[1] != 0 and abs(1.0 / args[1]) >= sys.float_info.min:
            # (an inverse that is subnormal or 0 would lose digits: such a constant keeps its division)
            expr = f"({_fmt(args[0], names, lang)} * {_fmt(1.0 / args[1], names, lang)})"
        elif op == "div" and isinstance(args[1], Var) and divides[args[1].k] > 1:
            d = args[1].k
            if d not in inverted:
                inverted.add(d)
                lines.append(f"const double {names[d]}_inv = (1.0 / {names[d]});" if lang == "c"
                             else f"{names[d]}_inv = 1.0 / {names[d]}")
            expr = f"({_fmt(args[0], names, lang)} * {names[d]}_inv)"
        else:
            template = OPS[op][2 if lang == "c" else 3]
            expr = template.format(*(_fmt(a, names, lang) for a in args))
        lines.append(f"const double {name} = {expr};" if lang == "c" else f"{name} = {expr}")
    return lines, [_fmt(o, names, lang) for o in outputs]


#: the helpers the emitted C calls (``hocbf/fastpath/c/prelude.c``), first in every kernel
C_PRELUDE = c_source("prelude.c")

#: the names the emitted Python code uses
PY_NAMESPACE: dict[str, object] = {
    "_pow": math.pow, "_atan2": math.atan2, "_hypot": math.hypot, "_fmod": math.fmod, "_rem": _remainder,
    "_max": _maximum, "_min": _minimum, "_copysign": math.copysign, "_sign": _sign, "_sqrt": math.sqrt,
    "_exp": math.exp, "_expm1": math.expm1, "_log": math.log, "_log1p": math.log1p, "_log2": math.log2,
    "_log10": math.log10, "_sin": math.sin, "_cos": math.cos, "_tan": math.tan, "_asin": math.asin,
    "_acos": math.acos, "_atan": math.atan, "_sinh": math.sinh, "_cosh": math.cosh, "_tanh": math.tanh,
    "_asinh": math.asinh, "_acosh": math.acosh, "_atanh": math.atanh, "_erf": math.erf, "_sigmoid": _sigmoid,
    "_floor": math.floor, "_ceil": math.ceil, "_trunc": math.trunc, "_round": round, "_isfinite": math.isfinite,
    "_isnan": math.isnan, "_nan": math.nan, "_inf": math.inf,
}
