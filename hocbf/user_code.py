"""Checks of the user's ``f``, ``g``, ``h`` once at set-up, and errors that name what to change.

The jet differentiates the user's batched functions on the whole batch (`hocbf.jet`). That is right
when each row of the output depends on its own state only, and when the derivatives can pass: no
numpy, no Python number taken from the state, no in-place write into ``x``. Each function is called
once on the sample states with every tensor computed from ``x`` or ``t`` watched; then one row is
perturbed to see that only that row's output moves. A failure of the jet itself is traced back to
the function and the pattern by `raise_diagnosed`.
"""
from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, NoReturn

import torch
import torch.utils._pytree as pytree
from torch import Tensor
from torch.func import grad, jvp
from torch.overrides import TorchFunctionMode

from .barrier import Barrier
from .errors import CastWarning, ConfigError, HocbfError, NonFiniteError, ShapeError, UserCodeError
from .jet import like_state, warn_device_copy
from .system import System

Fn = Callable[[Tensor, Tensor], Tensor]

#: tensor methods that turn a tensor into a Python number or bool (a branch on a value)
SCALAR = frozenset({"item", "__float__", "__int__", "__bool__", "__index__", "__complex__", "tolist"})
#: tensor methods that hand a tensor to numpy
NUMPY = frozenset({"numpy", "__array__"})
#: in-place methods that change no values
NOT_WRITES = frozenset({"requires_grad_", "retain_grad", "share_memory_", "record_stream"})
#: the augmented assignments (``x += 1``)
AUGMENTED = frozenset(f"__i{op}__" for op in ("add", "sub", "mul", "truediv", "floordiv", "mod", "pow", "matmul",
                                               "and", "or", "xor", "lshift", "rshift"))

#: the fix of each pattern; ``{fn}`` is ``Car.g``, ``{what}`` is ``g``
FIXES = {
    "scalar": ("{fn} takes a Python number from a tensor that depends on the state ({call}): hocbf differentiates "
               "{what} on a whole batch, where such a number is one value for every row and has no derivative. "
               "Write a branch with torch.where(cond, a, b) or a mask (out[mask] = ...), and keep values as tensors"),
    "numpy": ("{fn} hands a tensor that depends on the state to numpy ({call}): derivatives cannot pass through "
              "numpy. Use the torch function instead (torch.sin, torch.linalg.norm, torch.where, ...)"),
    "input": ("{fn} writes into its input {arg} in place ({call}): that changes the caller's states and breaks "
              "the derivatives. Build a new tensor instead ({arg} = {arg}.clone() first, or torch.stack / torch.cat)"),
    "dtype": ("{fn} mixes dtypes: the states are {dtype} and a tensor of another dtype meets them in one op. "
              "Create its tensors with dtype=x.dtype (torch.zeros(..., dtype=x.dtype), or W.to(x) for a constant W)"),
    "device": ("{fn} uses a tensor on another device than the states ({device}): create its tensors with "
               "device=x.device (or W.to(x) for a constant W)"),
}

#: how the user wrote each call the watch refuses
SPELLED = {"__float__": "float(...)", "__int__": "int(...)", "__bool__": "an `if` or bool() on a tensor",
           "__index__": "a tensor used as a Python index", "item": ".item()", "tolist": ".tolist()",
           "numpy": ".numpy()", "__array__": "a numpy function on a tensor, e.g. np.sin(x) or np.asarray(x)",
           "__setitem__": "{arg}[...] = ..."}

#: how a raw torch message shows each pattern (checked in order)
MESSAGES = (
    ("input", ("leaf Variable that requires grad is being used in an in-place",)),
    ("numpy", ("numpy", "Cannot access data pointer of Tensor that doesn't have storage")),
    ("scalar", ("_local_scalar_dense", ".item()", "data-dependent")),
    ("device", ("same device", "expected device", "device type")),
    ("dtype", ("scalar type", "same dtype", "dtype")),
)


class _Found(Exception):
    """A pattern seen by `_Watch`: ``kind`` (a key of `FIXES`), the call, the argument written into."""

    def __init__(self, kind: str, call: str, arg: str = "x") -> None:
        super().__init__(kind)
        self.kind, self.call, self.arg = kind, call, arg


class _Watch(TorchFunctionMode):
    """Marks every tensor computed from the inputs; refuses Python numbers, numpy and writes into an input."""

    def __init__(self, inputs: dict[str, Tensor]) -> None:
        super().__init__()
        self.inputs = {id(v): k for k, v in inputs.items()}
        self.dependent = set(self.inputs)
        self._keep: list[Tensor] = list(inputs.values())  # ids stay unique while the call runs

    def __torch_function__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        name = getattr(func, "__name__", str(func))
        tensors = [a for a in pytree.tree_leaves((args, kwargs)) if isinstance(a, Tensor)]
        dependent = any(id(a) in self.dependent for a in tensors)
        if dependent and name in SCALAR:
            raise _Found("scalar", SPELLED.get(name, name))
        if dependent and name in NUMPY:
            raise _Found("numpy", SPELLED.get(name, name))
        if args and isinstance(args[0], Tensor) and _writes(name):
            base = args[0] if args[0]._base is None else args[0]._base
            if id(base) in self.inputs:
                arg = self.inputs[id(base)]
                raise _Found("input", SPELLED.get(name, f"{arg}.{name}(...)").format(arg=arg), arg)
        out = func(*args, **kwargs)
        if dependent:
            for o in pytree.tree_leaves(out):
                if isinstance(o, Tensor):
                    self._keep.append(o)
                    self.dependent.add(id(o))
        if _writes(name) and args and isinstance(args[0], Tensor) and dependent:
            self.dependent.add(id(args[0]))  # a buffer written with a value of x depends on x
            self._keep.append(args[0])
        return out


def _writes(name: str) -> bool:
    """Whether a tensor method of this name writes into its first argument."""
    return name == "__setitem__" or name in AUGMENTED or (
        name.endswith("_") and not name.startswith("_") and name not in NOT_WRITES)


def _pattern(exc: BaseException) -> str | None:
    """The pattern a raw torch error shows, or ``None``."""
    text = str(exc)
    for kind, needles in MESSAGES:
        if any(n in text for n in needles):
            return kind
    return None


def _error(kind: str, fn: str, x: Tensor, call: str = "", arg: str = "x") -> UserCodeError:
    what = fn.rsplit(".", 1)[-1]
    return UserCodeError(FIXES[kind].format(fn=fn, what=what, call=call or "a torch call", arg=arg,
                                            dtype=x.dtype, device=x.device))


def call_watched(fn_name: str, fn: Fn, x: Tensor, t: Tensor) -> Tensor:
    """``fn(x, t)`` on copies of the inputs, refusing the patterns of `FIXES`; others name ``fn_name``."""
    xs, ts = x.clone(), t.clone()
    version = (xs._version, ts._version)
    try:
        with _Watch({"x": xs, "t": ts}):
            out = fn(xs, ts)
    except _Found as found:
        raise _error(found.kind, fn_name, x, found.call, found.arg) from None
    except HocbfError:
        raise
    except Exception as exc:  # a bad parameter (L = 0), a bad index: name the function and its input
        kind = _pattern(exc)
        if kind in ("dtype", "device"):
            raise _error(kind, fn_name, x) from exc
        raise ConfigError(f"{fn_name}(x, t) failed on sample states x of shape {tuple(x.shape)}: "
                          f"{type(exc).__name__}: {exc} (check {fn_name.split('.')[0]}'s parameters and code)") from exc
    if (xs._version, ts._version) != version:  # an in-place write the watch did not see
        raise _error("input", fn_name, x, "an in-place write", "x" if xs._version != version[0] else "t")
    return out


def _cast(fn_name: str, out: Tensor, x: Tensor) -> Tensor:
    """``out`` in the states' dtype and device, warning where the user's function should change."""
    if out.dtype == x.dtype and out.device == x.device:
        return out
    if out.device != x.device:
        warn_device_copy(fn_name, out, x)
    elif torch.finfo(out.dtype).eps > torch.finfo(x.dtype).eps:
        warnings.warn(f"{fn_name}(x, t) returns {out.dtype} for {x.dtype} states: hocbf casts it to {x.dtype}, "
                      f"but it was computed to {out.dtype}'s precision; create its tensors with dtype=x.dtype",
                      CastWarning, stacklevel=4)
    return out.to(dtype=x.dtype, device=x.device)


def check_rows(fn_name: str, fn: Fn, x: Tensor, t: Tensor, out: Tensor) -> None:
    """Perturb one state (and its time): only that row of ``fn``'s output may change."""
    B = x.shape[0]
    if B < 2:
        return
    k = B // 2
    x2, t2 = x.clone(), t.clone()
    x2[k] = 1.5 * x[k] + 0.5
    t2[k] = t[k] + 0.5
    try:
        out2 = fn(x2, t2).to(out).reshape(B, -1)
    except Exception:  # noqa: BLE001 - undefined at the perturbed state: rows cannot be compared there
        return
    base = out.reshape(B, -1)
    others = torch.ones(B, dtype=torch.bool, device=x.device)
    others[k] = False
    both = torch.isfinite(base) & torch.isfinite(out2)
    # relative to the output's own scale over the batch (not 1 + |h|: an h in small units would hide a mixing)
    scale = torch.where(both, base.abs(), torch.zeros_like(base)).amax(0, keepdim=True)
    moved = (((out2 - base).abs() > 1e-9 * (base.abs() + scale)) & both).any(1) | (both != torch.isfinite(base)).any(1)
    moved &= others
    if bool(moved.any()):
        rows = torch.nonzero(moved)[:, 0].tolist()
        shown = ", ".join(map(str, rows[:5])) + (", ..." if len(rows) > 5 else "")
        what = fn_name.rsplit(".", 1)[-1]
        raise UserCodeError(
            f"{fn_name} mixes rows of the batch: changing sample state {k} alone changed the output of state(s) "
            f"{shown} ({len(rows)} of {B - 1}). hocbf calls {what}(x, t) on a batch, one state per row of x, and "
            f"each row of the output must depend on its own row only: reduce over a state's entries (dim=-1), "
            f"not over the batch (a mean, sum, sort or cumsum over dim=0)")


def check_shapes(system: System, barrier: Barrier, x: Tensor, t: Tensor) -> int | None:
    """Call the user's ``f``, ``g``, ``h`` once and name the one that fails, has the wrong shape or dtype, is
    NaN/inf, mixes rows, or uses a pattern the autodiff jet cannot differentiate; the number of rows ``q``
    of a vector barrier (``h: (B, q)``), ``None`` for a scalar one (``h: (B,)``)."""
    B, n, m = x.shape[0], system.state_dim, system.control_dim
    q = None
    for what, fn, want in (("f", system.f, (B, n)), ("g", system.g, (B, n, m)), ("h", barrier.h, (B,))):
        name = f"{barrier.name if what == 'h' else system.name}.{what}"
        out = call_watched(name, fn, x, t)
        # (B, 1) is a vector barrier only when declared (labels): else it is taken for a slip of keepdim
        if what == "h" and isinstance(out, Tensor) and out.dim() == 2 and out.shape[0] == B and (
                out.shape[1] >= 2 or (out.shape[1] == 1 and barrier.labels is not None)):
            q = out.shape[1]
            want = (B, q)
        if not isinstance(out, Tensor) or tuple(out.shape) != want:
            got = tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__
            also = " or (B, q) for q rows (one row: declare labels)" if what == "h" else ""
            raise ShapeError(f"{name}(x, t) for x of shape {tuple(x.shape)} returned {got}, expected {want}{also}")
        if not out.is_floating_point():
            raise ShapeError(f"{name}(x, t) returned a {out.dtype} tensor, expected a float tensor of the states' "
                             f"dtype ({x.dtype})")
        out = _cast(name, out, x)
        finite = torch.isfinite(out.reshape(B, -1)).all(1)
        if not bool(finite.all()):
            i = int(torch.nonzero(~finite)[0])
            raise NonFiniteError(f"{name}(x, t) is NaN/inf at sample state {x[i].tolist()} (t = {float(t[i])}); "
                                 "fix it, or pass samples=(x, t) from the states where it is defined")
        check_rows(name, fn, x, t, out)
    return q


def _differentiate(fn: Fn, x: Tensor, t: Tensor) -> None:
    """``fn`` under the transforms of the jet: a ``jvp`` and the gradient of the batch sum."""
    jvp(fn, (x.clone(), t.clone()), (torch.ones_like(x), torch.ones_like(t)))
    grad(lambda x_, t_: fn(x_, t_).sum(), argnums=(0, 1))(x.clone(), t.clone())


def raise_diagnosed(system: System, barrier: Barrier, x: Tensor, t: Tensor, exc: Exception) -> NoReturn:
    """Raise the named error behind ``exc``, a failure of the jet of ``barrier`` on ``system`` at ``x``, ``t``."""
    if type(x) is not Tensor:  # being traced (the fast path): its own error says what failed
        raise exc
    t = t.to(dtype=x.dtype, device=x.device)
    for what, fn in (("f", system.f), ("g", system.g), ("h", barrier.h)):
        name = f"{barrier.name if what == 'h' else system.name}.{what}"
        call_watched(name, fn, x, t)
        try:
            _differentiate(like_state(fn, name), x, t)
        except Exception as inner:
            kind = _pattern(inner)
            if kind is not None:
                raise _error(kind, name, x, "under autodiff") from inner
            raise UserCodeError(f"{name}(x, t) cannot be differentiated by hocbf's autodiff: "
                                f"{_first_line(inner)}") from inner
    raise UserCodeError(f"the autodiff jet of {barrier.name} on {system.name} failed at states of shape "
                        f"{tuple(x.shape)}, though f, g and h each pass alone: {_first_line(exc)}") from exc


def _first_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
