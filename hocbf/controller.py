"""`Controller`: a nominal feedback law ``k(x, t)``; `as_controller` accepts a plain function too."""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from .edits import Edited
from .errors import ConfigError, HocbfError


class Controller(Edited, ABC):
    """A nominal controller; subclasses implement ``__call__`` for batches."""

    @abstractmethod
    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        """Nominal inputs ``(B, m)`` at states ``x: (B, n)`` and times ``t: (B,)``."""

    @property
    def name(self) -> str:
        return getattr(self, "plugin_name", type(self).__name__)


class FunctionController(Controller):
    """A plain function ``fn(x: (B, n), t: (B,)) → u: (B, m)`` as a `Controller`; array-likes become tensors."""

    def __init__(self, fn: Callable[[Tensor, Tensor], Any], name: str | None = None) -> None:
        self.fn = fn
        self._name = name or getattr(fn, "__name__", type(fn).__name__)

    @property
    def name(self) -> str:
        return self._name

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        try:
            u = self.fn(x, t)
        except HocbfError:
            raise
        except Exception as exc:
            raise ConfigError(f"controller {self.name}(x, t) failed on x of shape {tuple(x.shape)}: "
                              f"{type(exc).__name__}: {exc}") from exc
        if isinstance(u, Tensor):
            return u
        try:
            return torch.as_tensor(u, dtype=x.dtype, device=x.device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ConfigError(f"controller {self.name}(x, t) must return a tensor (B, m), got "
                              f"{type(u).__name__}") from exc

    def __repr__(self) -> str:
        return f"FunctionController({self.name})"


def as_controller(controller: Controller | Callable[[Tensor, Tensor], Any]) -> Controller:
    """A `Controller` from an instance or any callable ``(x, t) → u``; anything else is a `ConfigError`."""
    if isinstance(controller, Controller):
        return controller
    if isinstance(controller, str):
        raise ConfigError(f"controller {controller!r} is a name: build it with "
                          f"hocbf.make_controller({controller!r}, system=...), or pass a function (x, t) -> u")
    if not callable(controller):
        raise ConfigError(f"a controller is a hocbf.Controller or a function (x, t) -> u of shape (B, m), got "
                          f"{type(controller).__name__}")
    return FunctionController(controller)
