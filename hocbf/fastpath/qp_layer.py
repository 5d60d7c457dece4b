"""`qp_layer`: the safety filter's QP as a batched, exact, differentiable layer.

``u* = argmin ½‖u − k‖² s.t. A u >= b, lb <= u <= ub`` per state, forward by the exact dense QP in C
(`dense_qp`, Goldfarb–Idnani, the one the generated filter fuses) and backward by the QP's adjoint on its
active set in C (`backward.qp_adjoint`). A relaxed state (no ``u`` satisfies every row) gets the
least-violation solution, and the gradient of that relaxed problem from the torch ``active-set`` backend.
Off the CPU, or beyond the dense QP's sizes, the torch ``active-set`` backend runs instead (same answers).
"""
from __future__ import annotations

import torch
from torch import Tensor

from ..errors import ConfigError, ShapeError
from ..qp import QPProblem
from . import dense_qp
from .backward import with_adjoint


def qp_layer(k: Tensor, A: Tensor, b: Tensor, lb: Tensor | None = None, ub: Tensor | None = None) -> Tensor:
    """``u*: (B, m)`` for ``k: (B, m)``, ``A: (B, q, m)``, ``b: (B, q)`` and the box ``lb, ub: (B, m)`` or ``(m,)``
    (``None``: unbounded); differentiable in ``k``, ``A`` and ``b`` (the box is a constant)."""
    if not all(isinstance(v, Tensor) for v in (k, A, b)) or k.dim() != 2 or A.dim() != 3 or b.dim() != 2 \
            or A.shape[0] != k.shape[0] or A.shape[2] != k.shape[1] or tuple(b.shape) != tuple(A.shape[:2]):
        got = [tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__ for v in (k, A, b)]
        raise ShapeError(f"qp_layer takes k: (B, m), A: (B, q, m), b: (B, q); got shapes {got}")
    B, q, m = A.shape
    box = []
    for name, side in (("lb", lb), ("ub", ub)):
        if side is None:
            box.append(None)
            continue
        if not isinstance(side, Tensor) or tuple(side.shape) not in ((B, m), (m,)):
            raise ShapeError(f"qp_layer {name} must be a tensor of shape ({B}, {m}) or ({m},), got "
                             f"{tuple(side.shape) if isinstance(side, Tensor) else type(side).__name__}")
        if side.requires_grad and torch.is_grad_enabled():
            raise ConfigError(f"qp_layer gives no gradient for {name} (the box is a constant): detach it")
        box.append(side.detach().to(torch.float64).expand(B, m))
    from ..registry import make_solver

    torch_qp = make_solver("active-set")  # off the CPU, beyond the dense QP's sizes, and the relaxed states
    full = [torch.full((B, m), s * torch.inf, dtype=torch.float64) if v is None else v for v, s in zip(box, (-1, 1))]
    if k.device.type != "cpu" or m > dense_qp.MAXM or q > dense_qp.MAXQ:
        return torch_qp(QPProblem(k, A, b, *(None if v is None else v.to(k) for v in box))).u
    arrays = [v.detach().to(torch.float64).contiguous().numpy() for v in (k, A, b, *full)]
    u0, status, _ = dense_qp.solve(*arrays)
    u0, status = torch.from_numpy(u0), torch.from_numpy(status)

    def relaxed(i: Tensor) -> Tensor:
        return torch_qp(QPProblem(k[i], A[i], b[i], *(None if v is None else v[i].to(k) for v in box))).u

    if not (torch.is_grad_enabled() and any(v.requires_grad for v in (k, A, b))):
        return u0.to(k.dtype)
    return with_adjoint(u0, status, k, A, b, box[0], box[1], relaxed).to(k.dtype)
