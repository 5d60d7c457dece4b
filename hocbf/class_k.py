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
    """``α(s) = sign(s)|s|^p`` with ``p >= 1`` (``p = 1`` linear, ``p = 3`` cubic)."""

    def __init__(self, p: float = 1.0) -> None:
        if not p >= 1:
            raise ConfigError(f"class-K power p must be >= 1 (locally Lipschitz), got {p}")
        self.p = float(p)

    def __call__(self, s: Tensor) -> Tensor:
        return torch.sign(s) * s.abs() ** self.p

    def derivative(self, s: Tensor, k: int = 1) -> Tensor:
        if k == 0:
            return self(s)
        coef = math.prod(self.p - i for i in range(k))
        e = self.p - k
        base = s.abs() ** e if e > 0 else torch.ones_like(s)
        sign = torch.sign(s) if k % 2 == 0 else torch.ones_like(s)
        return coef * base * sign

    def __repr__(self) -> str:
        return f"Power(p={self.p:g})"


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
