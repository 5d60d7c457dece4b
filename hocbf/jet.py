"""The jet of ``h`` along the drift, by automatic differentiation (`torch.func`) on the whole batch.

For a barrier of relative degree ``r`` the jet holds ``h, ḣ, …, h^(r-1)`` (total time
derivatives along ``f``, ``∂/∂t`` included) and the two parts of ``h^(r) = drift + gain·u``:
``drift = L_f h^(r-1) + ∂_t h^(r-1)`` and ``gain = L_g h^(r-1)``. The HOCBF chain is then
evaluated on the jet, and a learned remainder corrects any order of it.

The user's ``f``, ``g``, ``h`` are batched and their rows are independent (checked once at set-up,
`hocbf.user_code`), so every Jacobian is block-diagonal over the batch: a forward-mode ``jvp``
with the batched drift as tangent gives each row's directional derivative, and the gradient of
the batch sum is each row's gradient. A vector barrier (``h: (B, q)``) gets each of its q rows'
gradients from one forward pass and q backward passes (`torch.func.vjp`, vmapped over the q cotangents). No per-sample ``vmap``: in-place writes into fresh
buffers, masks and ``torch.where`` work as they do outside the jet.
"""
from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.func import grad, jvp, vjp
from torch.overrides import TorchFunctionMode

from .barrier import Barrier
from .errors import CastWarning
from .system import System

Fn = Callable[[Tensor, Tensor], Tensor]
#: ``L_g φ = ∇φ · g`` for a scalar ``φ`` (``∇φ: (B, n)``) and for q rows (``(B, q, n)``)
_GAIN = {2: "bn,bnm->bm", 3: "bqn,bnm->bqm"}
Level = Callable[[Tensor, Tensor], tuple[Tensor, ...]]


@dataclass
class Jet:
    """``values: (B, r)`` = ``h … h^(r-1)``; ``drift: (B,)`` and ``gain: (B, m)`` make ``h^(r)``.

    For a vector barrier of q rows: ``values: (B, q, r)``, ``drift: (B, q)``, ``gain: (B, q, m)``.
    """

    values: Tensor
    drift: Tensor
    gain: Tensor

    @property
    def relative_degree(self) -> int:
        return self.values.shape[-1]

    def top(self, u: Tensor) -> Tensor:
        """``h^(r) = drift + gain·u``: ``(B,)`` (``(B, q)``) for ``u: (B, m)``."""
        return self.drift + (self.gain * (u if self.gain.dim() == 2 else u[:, None])).sum(-1)

    def corrected(self, delta: Tensor | None, sigma: Tensor | None) -> Jet:
        """The jet plus a remainder: ``delta: (B, r)`` = ``Δ_1 … Δ_r``, ``sigma: (B, m)`` = ``Σ_r``."""
        values, drift, gain = self.values, self.drift, self.gain
        if delta is not None:
            r = self.relative_degree
            values = torch.cat([values[:, :1], values[:, 1:] + delta[:, : r - 1]], dim=1)
            drift = drift + delta[:, r - 1]
        if sigma is not None:
            gain = gain + sigma
        return Jet(values, drift, gain)


def warn_device_copy(name: str, out: Tensor, x: Tensor) -> None:
    """`CastWarning`: ``name`` returns ``out`` on another device than the states ``x``."""
    warnings.warn(f"{name}(x, t) returns a tensor on {out.device} for states on {x.device}: hocbf copies it over "
                  "on every call; create its tensors with device=x.device", CastWarning, stacklevel=4)


def like_state(fn: Fn, name: str = "a user function") -> Fn:
    """``fn`` with its output cast to the state's dtype and device (a float32 ``f`` on float64 states);
    a copy between devices warns once (`CastWarning`), naming ``name``."""
    warned = []

    def cast(x: Tensor, t: Tensor) -> Tensor:
        out = fn(x, t)
        if isinstance(out, Tensor) and out.is_floating_point() and (out.dtype != x.dtype or out.device != x.device):
            if out.device != x.device and not warned:
                warned.append(True)
                warn_device_copy(name, out, x)
            out = out.to(dtype=x.dtype, device=x.device)
        return out

    return cast


def _along_drift(level: Level, f: Fn) -> Level:
    """One more order: append ``d/dt`` of the last value, ``∇φ·f + ∂_t φ`` (row by row)."""

    def next_level(x: Tensor, t: Tensor) -> tuple[Tensor, ...]:
        values, tangents = jvp(level, (x, t), (f(x, t), torch.ones_like(t)))
        return (*values, tangents[-1])

    return next_level


class NormAsSqrt(TorchFunctionMode):
    """The 2-norms of user code as ``sqrt(Σ x²)``, 0 with zero derivatives at the zero vector (torch's subgradient).

    In torch 2.13 the gradient of a second-order forward derivative of ``linalg.vector_norm`` fails ("one of the
    variables needed for gradient computation has been modified by an inplace operation"), so a barrier of
    relative degree >= 3 written with ``torch.linalg.norm`` (or ``Tensor.norm``) could not be differentiated.
    `levels` runs ``h`` under this mode from the third order on, and ``f`` from the fourth."""

    def __torch_function__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204 - torch's protocol
        kwargs = kwargs or {}
        if func in _NORMS:
            out = _sqrt_norm(func, args, kwargs)
            if out is not None:
                return out
        return func(*args, **kwargs)


#: name of the order argument and its default, per norm function (``(x, ord/p, dim, keepdim)`` positionally);
#: the aten op is what the fast path's functional graphs of user code call
_NORMS = {torch.linalg.norm: ("ord", None), torch.linalg.vector_norm: ("ord", 2), torch.norm: ("p", "fro"),
          Tensor.norm: ("p", "fro"), torch.ops.aten.linalg_vector_norm.default: ("ord", 2)}


def _sqrt_norm(func: Callable, args: tuple, kwargs: dict) -> Tensor | None:
    """``sqrt(Σ x²)`` for a 2-norm (or Frobenius) call of ``func``, else None (another order, complex, out=/dtype=)."""
    names = (_NORMS[func][0], "dim", "keepdim")
    kwargs = {k: v for k, v in kwargs.items() if not (k in ("dtype", "out") and v is None)}  # Tensor.norm passes them
    if len(args) > 4 or set(kwargs) - set(names) or not isinstance(args[0], Tensor):
        return None
    x, bound = args[0], dict(zip(names, args[1:]), **kwargs)
    order, dim, keepdim = bound.get(names[0], _NORMS[func][1]), bound.get("dim"), bool(bound.get("keepdim", False))
    if not x.is_floating_point() or order not in (None, 2, 2.0, "fro"):
        return None
    if func is torch.linalg.norm and order == 2 and not (isinstance(dim, int) or (dim is None and x.dim() == 1)):
        return None  # the spectral norm of a matrix
    if isinstance(dim, (list, tuple)) and not dim:
        dim = None  # aten's "every dimension"
    s = (x * x).sum(dim=dim, keepdim=keepdim) if dim is not None else (x * x).sum()
    positive = s > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, s, torch.ones_like(s))), torch.zeros_like(s))


def _norms_as_sqrt(fn: Fn) -> Fn:
    """``fn`` run under `NormAsSqrt`."""
    def run(x: Tensor, t: Tensor) -> Tensor:
        with NormAsSqrt():
            return fn(x, t)

    return run


def levels(system: System, barrier: Barrier, order: int) -> Level:
    """Batched ``(x: (B, n), t: (B,)) → (h, ḣ, …, h^(order-1))``, each ``(B,)``, along the drift."""
    f, h = like_state(system.f, f"{system.name}.f"), like_state(barrier.h, f"{barrier.name}.h")
    if order >= 3:  # h under two forward derivatives and a gradient; f one fewer (see NormAsSqrt)
        h = _norms_as_sqrt(h)
    if order >= 4:
        f = _norms_as_sqrt(f)
    level: Level = lambda x, t: (h(x, t),)  # noqa: E731
    for _ in range(order - 1):
        level = _along_drift(level, f)
    return level


def _gradient_of_last(level: Level, vector: bool = False) -> Callable[[Tensor, Tensor],
                                                                      tuple[tuple[Tensor, Tensor], tuple[Tensor, ...]]]:
    """``(x, t) → ((∇_x φ: (B, n), ∂_t φ: (B,)), values)`` for the last value ``φ`` of ``level``;
    ``((B, q, n), (B, q))`` for a ``vector`` one, ``φ: (B, q)``: one forward pass, and the q backward passes
    batched by ``vmap`` over the cotangents (one by one where a backward op has no batching rule)."""

    def last_sum(x: Tensor, t: Tensor) -> tuple[Tensor, tuple[Tensor, ...]]:
        values = level(x, t)
        return values[-1].sum(), values  # block-diagonal Jacobian: the sum's gradient is each row's

    if not vector:
        return grad(last_sum, argnums=(0, 1), has_aux=True)

    batched = [True]  # the q backward passes as one vmap, until a backward op refuses vmap

    def gradient(x: Tensor, t: Tensor) -> tuple[tuple[Tensor, Tensor], tuple[Tensor, ...]]:
        last, backward, values = vjp(lambda x_, t_: (lambda v: (v[-1], v))(level(x_, t_)), x, t, has_aux=True)
        B, q = last.shape
        if batched[0]:
            eye = torch.eye(q, dtype=last.dtype, device=last.device)[:, None, :].expand(q, B, q)
            try:
                gx, gt = torch.vmap(backward)(eye)  # row i's cotangent is e_i on every state
                return (gx.transpose(0, 1), gt.transpose(0, 1)), values
            except Exception:  # noqa: BLE001 - a backward without a batching rule: one pass per row
                batched[0] = False
        rows = []
        for i in range(q):  # a loop over the q rows, not over states
            cotangent = torch.zeros_like(last)
            cotangent[:, i] = 1
            rows.append(backward(cotangent))
        return (torch.stack([gx for gx, _ in rows], 1), torch.stack([gt for _, gt in rows], 1)), values

    return gradient


def jet_function(system: System, barrier: Barrier, r: int, vector: bool = False) -> Callable[[Tensor, Tensor], Jet]:
    """Batched ``(x: (B, n), t: (B,)) → Jet`` for relative degree ``r``, by autodiff (q rows: a vector jet)."""
    f, g = like_state(system.f, f"{system.name}.f"), like_state(system.g, f"{system.name}.g")
    gradient = _gradient_of_last(levels(system, barrier, r), vector)

    def jet(x: Tensor, t: Tensor) -> Jet:
        t = t.to(dtype=x.dtype, device=x.device)
        (gx, gt), values = gradient(x, t)
        fx = f(x, t)
        drift = (gx * (fx if gx.dim() == 2 else fx[:, None])).sum(-1) + gt
        gain = torch.einsum(_GAIN[gx.dim()], gx, g(x, t))
        return Jet(torch.stack(values, dim=-1), drift, gain)

    return jet


def lie_gain(system: System, barrier: Barrier, order: int, x: Tensor, t: Tensor, vector: bool = False) -> Tensor:
    """``L_g h^(order-1)`` at ``x: (B, n)``: ``(B, m)`` (``(B, q, m)`` for q rows; the relative-degree test)."""
    return lie_gain_and_size(system, barrier, order, x, t, vector)[0]


def lie_gain_and_size(system: System, barrier: Barrier, order: int, x: Tensor, t: Tensor,
                      vector: bool = False) -> tuple[Tensor, Tensor]:
    """``L_g φ = ∇φ·g`` for ``φ = h^(order-1)`` and the size of its terms ``|∇φ|·|g|`` (the scale its rounding
    error is relative to), both ``(B, m)`` (``(B, q, m)`` for q rows)."""
    t = t.to(dtype=x.dtype, device=x.device)
    (gx, _), _ = _gradient_of_last(levels(system, barrier, order), vector)(x, t)
    g = like_state(system.g, f"{system.name}.g")(x, t)
    return torch.einsum(_GAIN[gx.dim()], gx, g), torch.einsum(_GAIN[gx.dim()], gx.abs(), g.abs())
