"""Extended class-K functions ``α`` (strictly increasing, ``α(0) = 0``, locally Lipschitz)."""
from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from .errors import ConfigError


class ClassK:
    """An extended class-K function applied elementwise; ``derivative(s, k)`` is ``α^(k)(s)``.

    Subclasses implement ``__call__`` and may give closed-form derivatives; the default
    derivative differentiates ``__call__`` with autodiff.
    """

    def __call__(self, s: Tensor) -> Tensor:
        raise NotImplementedError

    def derivative(self, s: Tensor, k: int = 1) -> Tensor:
        """The ``k``-th derivative ``α^(k)(s)``, same shape as ``s``."""
        if k == 0:
            return self(s)
        fn: Callable[[Tensor], Tensor] = self.__call__
        for _ in range(k):
            fn = _elementwise_grad(fn)
        return fn(s)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


def _elementwise_grad(fn: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    def grad(s: Tensor) -> Tensor:
        flat = s.reshape(-1)
        return torch.func.vmap(torch.func.grad(lambda v: fn(v.reshape(1))[0]))(flat).reshape(s.shape)
    return grad


class Linear(ClassK):
    """``α(s) = s`` (the exponential CBF's choice)."""

    def __call__(self, s: Tensor) -> Tensor:
        return s

    def derivative(self, s: Tensor, k: int = 1) -> Tensor:
        return s if k == 0 else (torch.ones_like(s) if k == 1 else torch.zeros_like(s))


class Cubic(ClassK):
    """``α(s) = s³``."""

    def __call__(self, s: Tensor) -> Tensor:
        return s**3

    def derivative(self, s: Tensor, k: int = 1) -> Tensor:
        coeffs = {0: s**3, 1: 3 * s**2, 2: 6 * s, 3: torch.full_like(s, 6.0)}
        return coeffs.get(k, torch.zeros_like(s))


class Power(ClassK):
    """``α(s) = sign(s)|s|^p`` with ``p >= 1`` (``p = 1`` linear, ``p = 3`` cubic).

    A float tensor ``p`` (shape ``()``) is a run-time parameter of the filter, ``"<barrier>.alpha<j>.p"`` for
    the chain's order ``j``: read at every call, set by `SafetyFilter.update`, and differentiable (``p >= 1`` is
    checked on its value here)."""

    def __init__(self, p: float | Tensor = 1.0) -> None:
        value = float(p.detach()) if isinstance(p, Tensor) and p.dim() == 0 and p.is_floating_point() else p
        if isinstance(value, Tensor) or not value >= 1:
            what = f"a float tensor of shape {tuple(p.shape)}" if isinstance(value, Tensor) else value
            raise ConfigError(f"class-K power p must be a number >= 1 (locally Lipschitz) or a 0-d float tensor, "
                              f"got {what}")
        if isinstance(p, Tensor):
            self.p: float | Tensor = p
            self.runtime_params = ("p",)
        else:
            self.p = float(p)

    def __call__(self, s: Tensor) -> Tensor:
        return torch.sign(s) * s.abs() ** self.p

    def derivative(self, s: Tensor, k: int = 1) -> Tensor:
        if k == 0:
            return self(s)
        coef = math.prod(self.p - i for i in range(k))
        e = self.p - k
        if isinstance(e, Tensor):  # no branch on a run-time value: |s|^0 = 1 where e <= 0
            base = s.abs() ** e.clamp(min=0.0)
        else:
            base = s.abs() ** e if e > 0 else torch.ones_like(s)
        sign = torch.sign(s) if k % 2 == 0 else torch.ones_like(s)
        return coef * base * sign

    def __repr__(self) -> str:
        return f"Power(p={float(self.p):g})"


class FunctionClassK(ClassK):
    """Wraps any elementwise torch function ``fn`` as a class-K function (derivatives by autodiff)."""

    def __init__(self, fn: Callable[[Tensor], Tensor], name: str | None = None) -> None:
        if not callable(fn):
            raise ConfigError(f"class-K function must be callable, got {fn!r}")
        self.fn = fn
        self._name = name or getattr(fn, "__name__", "fn")

    def __call__(self, s: Tensor) -> Tensor:
        return self.fn(s)

    def __repr__(self) -> str:
        return f"FunctionClassK({self._name})"


#: where `check_class_k` samples ``α``: a grid over [-10, 10] through 0
SAMPLES = 401


def check_class_k(alpha: ClassK, name: str = "alpha") -> None:
    """Refuse an ``alpha`` that is not extended class-K on samples: ``α(0) ≠ 0``, not strictly increasing,
    NaN/inf, or not elementwise (the error names ``name``)."""
    s = torch.linspace(-10.0, 10.0, SAMPLES, dtype=torch.float64)  # the middle sample is exactly 0
    try:
        with torch.no_grad():  # a run-time parameter that requires grad (Power(p=tensor)) is only sampled here
            v = alpha(s)
    except Exception as exc:  # a user function that fails on a plain tensor
        raise ConfigError(f"{name} = {alpha!r} failed on sample values s: {type(exc).__name__}: {exc}") from exc
    if not isinstance(v, Tensor) or tuple(v.shape) != tuple(s.shape):
        got = tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__
        raise ConfigError(f"{name} = {alpha!r} must map a tensor elementwise: s of shape {tuple(s.shape)} gave {got}")
    v = v.to(torch.float64)
    if not bool(torch.isfinite(v).all()):
        i = int(torch.nonzero(~torch.isfinite(v))[0])
        raise ConfigError(f"{name} = {alpha!r} is NaN/inf at s = {float(s[i]):g}; a class-K function is finite")
    zero = float(v[SAMPLES // 2])
    if abs(zero) > 1e-12:
        raise ConfigError(f"{name} = {alpha!r} is not class-K: alpha(0) = {zero:.6g}, it must be 0")
    step = v[1:] - v[:-1]
    if not bool((step > 0).all()):
        i = int(torch.nonzero(step <= 0)[0])
        raise ConfigError(f"{name} = {alpha!r} is not class-K: it must increase strictly, but alpha({float(s[i]):g}) = "
                          f"{float(v[i]):.6g} and alpha({float(s[i + 1]):g}) = {float(v[i + 1]):.6g}")


def as_class_k(alpha: ClassK | Callable[[Tensor], Tensor] | str) -> ClassK:
    """A `ClassK` from an instance, a plain function, or a registered name (``"linear"``)."""
    if isinstance(alpha, ClassK):
        return alpha
    if isinstance(alpha, str):
        from .registry import make

        return make("class_k", alpha)
    if isinstance(alpha, type) and issubclass(alpha, ClassK):
        return alpha()
    return FunctionClassK(alpha)
