"""`System`: a control-affine model ``x' = f(x, t) + g(x, t) u`` with named float parameters."""
from __future__ import annotations

import copy
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor

from .edits import Edited
from .errors import ConfigError, ShapeError

Bounds = tuple[Sequence[float], Sequence[float]]


class System(Edited, ABC):
    """A control-affine system; subclasses set ``state_dim``, ``control_dim``, ``defaults``
    and implement ``f`` and ``g`` for batches.

    Args:
        control_bounds: ``(u_min, u_max)``, each of length ``control_dim``; overrides the
            class attribute of the same name (``None``: no input box).
        **params: named float parameters; names not in ``defaults`` are rejected.
    """

    state_dim: ClassVar[int]
    control_dim: ClassVar[int]
    defaults: ClassVar[dict[str, float]] = {}
    control_bounds: Bounds | None = None
    _params: dict[str, float] = {}  # never mutated: a subclass whose __init__ skips System.__init__ has none

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        clash = sorted(name for name in cls.__dict__.get("defaults", {}) if hasattr(System, name))
        if clash:
            raise ConfigError(f"{cls.__name__} parameter name(s) {clash} shadow System attributes "
                              "(f, g, params, ...); rename them, e.g. 'gravity' for 'g'")

    def __init__(self, *, control_bounds: Bounds | None | str = "default", **params: float) -> None:
        unknown = sorted(set(params) - set(self.defaults))
        if unknown:
            raise ConfigError(
                f"{type(self).__name__} has no parameter(s) {unknown}; "
                f"its parameters are {sorted(self.defaults)}"
            )
        values = {name: _number(type(self).__name__, name, value) for name, value in {**self.defaults, **params}.items()}
        self._params = values
        if control_bounds != "default":
            self.control_bounds = _check_bounds(type(self).__name__, control_bounds, self.control_dim)

    @property
    def params(self) -> dict[str, float]:
        """A copy of the named parameters."""
        return dict(self._params)

    def __setattr__(self, name: str, value: Any) -> None:
        params = self.__dict__.get("_params")
        if params is not None and name in params:  # a parameter: checked, and in a new dict (never mutated)
            self._params = {**params, name: _number(type(self).__name__, name, value)}
            return
        super().__setattr__(name, value)

    def __getattr__(self, name: str) -> Any:
        params = self.__dict__.get("_params")
        if params is not None and name in params:
            return params[name]
        raise AttributeError(f"{type(self).__name__!s} has no attribute {name!r}")

    def with_params(self, **changes: float) -> System:
        """A new system with some parameters changed (nominal → real); ``self`` is unchanged."""
        new = copy.copy(self)
        System.__init__(new, control_bounds=self.control_bounds, **{**self._params, **changes})
        return new

    @abstractmethod
    def f(self, x: Tensor, t: Tensor) -> Tensor:
        """Drift ``(B, n)`` at states ``x: (B, n)`` and times ``t: (B,)``."""

    @abstractmethod
    def g(self, x: Tensor, t: Tensor) -> Tensor:
        """Input matrix ``(B, n, m)`` at states ``x: (B, n)`` and times ``t: (B,)``."""

    def dynamics(self, x: Tensor, t: Tensor, u: Tensor) -> Tensor:
        """``x' = f + g u``: ``(B, n)`` for ``u: (B, m)``."""
        return self.f(x, t) + torch.einsum("bnm,bm->bn", self.g(x, t), u)

    def bounds(self, like: Tensor) -> tuple[Tensor, Tensor] | None:
        """The input box as tensors ``(m,)`` of ``like``'s dtype and device, or ``None``."""
        if self.control_bounds is None:
            return None
        lo, hi = self.control_bounds
        return (torch.as_tensor(lo, dtype=like.dtype, device=like.device),
                torch.as_tensor(hi, dtype=like.dtype, device=like.device))

    @property
    def name(self) -> str:
        return getattr(self, "plugin_name", type(self).__name__)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v:g}" for k, v in self._params.items())
        return f"{type(self).__name__}({args})"


def check_batch(system: System, x: Any, t: Any = None, what: str = "x") -> None:
    """Refuse states that are not a float tensor ``(B, n)``, or times not ``(B,)``, naming the argument."""
    n = system.state_dim
    if not isinstance(x, Tensor) or not x.is_floating_point() or x.ndim != 2 or x.shape[1] != n:
        got = (f"a {x.dtype} tensor of shape {tuple(x.shape)}" if isinstance(x, Tensor) else type(x).__name__)
        raise ShapeError(f"{what} must be a float tensor of shape (B, {n}) for {system.name} (one state per row), "
                         f"got {got}")
    if t is not None and (not isinstance(t, Tensor) or tuple(t.shape) != (x.shape[0],)):
        got = f"shape {tuple(t.shape)}" if isinstance(t, Tensor) else type(t).__name__
        raise ShapeError(f"t must be a tensor of shape ({x.shape[0]},), one time per state of {what}, got {got}")


def _number(owner: str, name: str, value: Any) -> float:
    """A system parameter's value as a finite float, else a `ConfigError` naming it."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{owner} parameter {name!r} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ConfigError(f"{owner} parameter {name!r} must be a finite number, got {value!r}")
    return number


def _check_bounds(owner: str, bounds: Bounds | None, m: int) -> Bounds | None:
    if bounds is None:
        return None
    try:
        lo, hi = ([float(v) for v in side] for side in bounds)
    except (TypeError, ValueError):
        raise ConfigError(f"{owner} control_bounds must be (u_min, u_max) lists, got {bounds!r}") from None
    if len(lo) != m or len(hi) != m:
        raise ConfigError(f"{owner} control_bounds need {m} entries per side, got {bounds!r}")
    if any(math.isnan(v) for v in (*lo, *hi)):
        raise ConfigError(f"{owner} control_bounds must be numbers (±inf for no bound), got NaN in {bounds!r}")
    if any(a > b for a, b in zip(lo, hi)):
        raise ConfigError(f"{owner} control_bounds have u_min > u_max: {bounds!r}")
    return (tuple(lo), tuple(hi))
