"""Run-time parameters: tensor attributes of a filter's barriers and controller that change between calls.

A barrier or controller declares them by name in its ``runtime_params`` class attribute (e.g. a
moving obstacle's ``("center", "velocity")``, a go-to-goal controller's ``("goal",)``); each is a
float tensor attribute of a fixed shape. The filter knows them as ``"<owner>.<attribute>"``, the owner
being the barrier's or controller's name (``"moving-circle.center"``, ``"go-to-goal.goal"``; a second
barrier of the same name is ``"moving-circle#2"``). `SafetyFilter.update` sets them; the autodiff
filter reads the attributes at each call, and the generated code reads them from one input vector
``p: (P,)`` packed here at each call, so a change never retraces.

Threads: the user's barrier and controller read their parameters from their own attributes, so a call's
``params=`` is applied to those attributes for the call and restored after it, under `PARAMS_LOCK`; every
call of a filter that has run-time parameters holds that lock too, so no call sees another call's values.
Calls of such filters from several threads are therefore serialized (correct, not concurrent); a filter
without run-time parameters takes it only for its autodiff rows (torch.func's forward-mode levels are
process-global, and two threads' jets corrupt each other), not in its generated code. `SafetyFilter.update`
holds the lock as well.
"""
from __future__ import annotations

import math
import threading
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .errors import ConfigError, ShapeError


#: held while run-time parameters are set or applied, and by every call of a filter that has some (see above)
PARAMS_LOCK = threading.RLock()


@dataclass(frozen=True)
class Param:
    """One run-time parameter: ``owner.attr`` of ``shape``, at ``offset`` in the packed vector."""

    key: str
    owner: Any
    attr: str
    shape: tuple[int, ...]
    offset: int

    @property
    def size(self) -> int:
        return math.prod(self.shape)


def declared(owner: Any) -> tuple[str, ...]:
    """The names in ``owner.runtime_params`` (none when it declares none)."""
    names = getattr(owner, "runtime_params", ())
    if isinstance(names, str):
        raise ConfigError(f"{type(owner).__name__}.runtime_params must be a tuple of attribute names, got {names!r}")
    return tuple(names)


class RunTimeParams:
    """The run-time parameters of ``owners`` (``(name, object)`` pairs: barriers, then the controller)."""

    def __init__(self, owners: Sequence[tuple[str, Any] | tuple[str, Any, Sequence[tuple[str, Any, str]]]]) -> None:
        """``owners``: ``(name, object)`` pairs, or ``(name, object, extra)`` where ``extra`` holds
        ``(key, holder, attribute)`` triples named under the same label (a chain's tensor constants)."""
        self.params: dict[str, Param] = {}
        seen: set[int] = set()
        counts: dict[str, int] = {}
        offset = 0
        for name, owner, *more in owners:
            extra = list(more[0]) if more else []
            fresh = owner is not None and id(owner) not in seen
            entries = [(attr, owner, attr) for attr in declared(owner)] if fresh else []
            entries += extra
            if not entries:
                continue
            if owner is not None:
                seen.add(id(owner))
            counts[name] = counts.get(name, 0) + 1
            label = name if counts[name] == 1 else f"{name}#{counts[name]}"
            for key, holder, attr in entries:
                value = _current(holder, attr, f"{label}.{key}")
                param = Param(f"{label}.{key}", holder, attr, tuple(value.shape), offset)
                if param.key in self.params:
                    raise ConfigError(f"run-time parameter {param.key!r} is declared twice (a barrier attribute "
                                      f"named like its chain's tensor constants {key!r}): rename the attribute")
                self.params[param.key] = param
                offset += param.size
        self.size = offset
        self._packed: tuple[list, Tensor] | None = None

    @classmethod
    def of(cls, source: Any) -> RunTimeParams:
        """The run-time parameters of a `SafetyFilter`'s barriers (with their chains' constants given as tensors,
        ``"<barrier>.c"`` / ``"<barrier>.K"``) and controller."""
        owners: list = [(cbf.barrier.name, cbf.barrier,
                         [(key, cbf, attr) for key, attr in getattr(cbf, "tensor_constants", ())] + _class_k(cbf))
                        for cbf in source.cbfs]
        if source.controller is not None:
            owners.append((source.controller.name, source.controller))
        return cls(owners)

    def __bool__(self) -> bool:
        return self.size > 0

    def keys(self) -> list[str]:
        return list(self.params)

    def values(self) -> dict[str, Tensor]:
        """The current values (copies), by key."""
        return {key: _current(p.owner, p.attr, key).clone() for key, p in self.params.items()}

    def requires_grad(self) -> bool:
        """Whether a current value requires grad (the cheap test of `requiring_grad`)."""
        for p in self.params.values():
            if getattr(getattr(p.owner, p.attr), "requires_grad", False):
                return True
        return False

    def requiring_grad(self) -> list[str]:
        """The keys whose current value requires grad (a gradient of ``u`` is asked for them)."""
        return [key for key, p in self.params.items() if _current(p.owner, p.attr, key).requires_grad]

    def set(self, changes: Mapping[str, Any]) -> None:
        """Set ``changes[key]`` (array-likes of each parameter's shape) on the owners; all or none."""
        checked = self.checked(changes)
        with PARAMS_LOCK:
            for key, v in checked.items():
                setattr(self.params[key].owner, self.params[key].attr, v)

    @contextmanager
    def applied(self, changes: Mapping[str, Any] | None) -> Iterator[None]:
        """Within: ``changes`` set as by `set`; after, every owner's attribute is the object it was
        (a call's ``params=``: the stored parameters are unchanged); under `PARAMS_LOCK`, so that no other
        thread's call sees them, nor saves them as the stored ones."""
        new = self.checked({} if changes is None else changes)
        with PARAMS_LOCK:
            saved = [(self.params[key].owner, self.params[key].attr,
                      getattr(self.params[key].owner, self.params[key].attr)) for key in new]
            try:
                for key, v in new.items():
                    setattr(self.params[key].owner, self.params[key].attr, v)
                yield
            finally:
                for owner, attr, value in saved:
                    setattr(owner, attr, value)

    def checked(self, changes: Mapping[str, Any]) -> dict[str, Tensor]:
        """``changes`` as float64 tensors of each parameter's shape, or an error naming the parameter."""
        if not isinstance(changes, Mapping):
            raise ConfigError(f"run-time parameters must be a dict {{name: value}}, got {type(changes).__name__}; "
                              f"this filter's are: {self._names()}")
        unknown = sorted(set(changes) - set(self.params))
        if unknown:
            raise ConfigError(f"unknown run-time parameter(s) {unknown}; this filter's are: {self._names()}")
        new = {}
        for key, value in changes.items():
            p = self.params[key]
            try:
                v = torch.as_tensor(value, dtype=torch.float64)
            except (TypeError, ValueError, RuntimeError):
                raise ConfigError(f"run-time parameter {key!r} must be numbers of shape {p.shape}, got {value!r}") from None
            if tuple(v.shape) != p.shape and not (v.numel() == p.size and v.dim() <= 1):
                raise ShapeError(f"run-time parameter {key!r} has shape {p.shape}, got {tuple(v.shape)} (one value "
                                 f"shared by every state); this filter's are: {self._names(shapes=True)}")
            if not bool(torch.isfinite(v).all()):
                raise ConfigError(f"run-time parameter {key!r} must be finite, got {v.tolist()}")
            new[key] = v.reshape(p.shape).clone()
        return new

    def _names(self, shapes: bool = False) -> str:
        return ", ".join(f"{k!r} {p.shape}" if shapes else repr(k) for k, p in self.params.items()) or (
            "none (no barrier or controller declares runtime_params)")

    def vector(self) -> Tensor:
        """The current values packed in key order: ``(P,)`` float64 (rebuilt only after a change)."""
        if self._packed is not None:
            for owner, attr, value, version in self._packed[0]:
                if getattr(owner, attr) is not value or value._version != version:
                    break
            else:
                return self._packed[1]
        parts, seen = [], []
        for key, p in self.params.items():
            v = _current(p.owner, p.attr, key)
            if tuple(v.shape) != p.shape:
                raise ShapeError(f"run-time parameter {key!r} changed shape from {p.shape} to {tuple(v.shape)}: "
                                 "set it with SafetyFilter.update (same shape), or rebuild the filter")
            parts.append(v.detach().to(torch.float64).reshape(-1))
            seen.append((p.owner, p.attr, v, v._version))  # held, so an attribute set anew is told apart
        packed = torch.cat(parts).contiguous() if parts else torch.zeros(0, dtype=torch.float64)
        self._packed = (seen, packed)
        return packed

    def graph_vector(self) -> Tensor:
        """`vector` with the autograd graph to each current value (``(P,)`` float64; a gradient of ``p`` reaches
        the tensors that require grad)."""
        parts = [_current(p.owner, p.attr, key).to(torch.float64).reshape(-1) for key, p in self.params.items()]
        return torch.cat(parts) if parts else torch.zeros(0, dtype=torch.float64)

    @contextmanager
    def substituted(self, p: Tensor) -> Iterator[None]:
        """Within: each owner's attribute is its slice of ``p: (P,)`` (the trace reads them as inputs)."""
        saved = [(q.owner, q.attr, getattr(q.owner, q.attr)) for q in self.params.values()]
        try:
            for q in self.params.values():
                setattr(q.owner, q.attr, p[q.offset:q.offset + q.size].reshape(q.shape))
            yield
        finally:
            for owner, attr, value in saved:
                setattr(owner, attr, value)


def _class_k(cbf: Any) -> list[tuple[str, Any, str]]:
    """The run-time parameters of a chain's class-K functions (``Power(p=tensor)``): ``("alpha<j>.<attr>", α,
    attr)`` for order ``j`` (``alpha<j>[<row>]`` for a vector barrier's per-row ones), each function once."""
    found, seen = [], set()
    for j, alpha in enumerate(getattr(cbf, "alphas", ()), start=1):
        rows = alpha if isinstance(alpha, tuple) else (alpha,)
        for i, a in enumerate(rows):
            for attr in declared(a):
                if (id(a), attr) not in seen:
                    seen.add((id(a), attr))
                    found.append((f"alpha{j}{f'[{i}]' if isinstance(alpha, tuple) else ''}.{attr}", a, attr))
    return found


def _current(owner: Any, attr: str, key: str) -> Tensor:
    """``owner.attr`` as a float tensor, or a `ConfigError` naming ``key``."""
    value = getattr(owner, attr, None)
    if not isinstance(value, Tensor) or not value.is_floating_point():
        raise ConfigError(f"run-time parameter {key!r}: {type(owner).__name__}.{attr} must be a float tensor "
                          f"(it is listed in runtime_params), got {type(value).__name__}")
    return value
