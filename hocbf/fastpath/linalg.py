"""Small dense linear algebra as elementary torch ops, for the functionalized trace of ``f``, ``g`` and ``h``.

`DECOMPOSITIONS` maps ``solve``, ``inv``, ``det``, ``cross`` and ``cholesky`` (their aten ops) to formulas in
``+ − × ÷ √`` that autodiff differentiates into ops with scalar rules (torch's own derivative of ``det`` goes
through an SVD): the determinant by cofactor expansion, the inverse and ``solve`` by the adjugate (Cramer's
rule), Cholesky by its recurrence. They apply to matrices up to `MAX_N` × `MAX_N` (a mass matrix, a
rotation, an inertia); a larger one keeps torch's op, which has no rule (the fast path then says so). The
kernel is validated against autodiff, so a matrix where Cramer's rule loses digits is caught at set-up.
"""
from __future__ import annotations

from collections.abc import Callable
from itertools import permutations

import torch
from torch import Tensor

#: the largest matrix the formulas take (the cofactor expansion costs n! products)
MAX_N = 4

aten = torch.ops.aten


def _sign(p: tuple[int, ...]) -> int:
    """The sign of a permutation."""
    sign, seen = 1, list(p)
    for i in range(len(seen)):
        while seen[i] != i:
            j = seen[i]
            seen[i], seen[j] = seen[j], seen[i]
            sign = -sign
    return sign


def det(A: Tensor) -> Tensor:
    """``det A`` of ``A: (..., n, n)`` by the Leibniz sum (n <= `MAX_N`): ``(...)``."""
    n = A.shape[-1]
    if n == 1:
        return A[..., 0, 0]
    if n == 2:
        return A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    total = None
    for p in permutations(range(n)):
        term = A[..., 0, p[0]]
        for i in range(1, n):
            term = term * A[..., i, p[i]]
        term = term if _sign(p) > 0 else -term
        total = term if total is None else total + term
    return total


def adjugate(A: Tensor) -> Tensor:
    """``adj A`` (the transposed cofactors, ``adj A · A = det A · I``) of ``A: (..., n, n)``."""
    n = A.shape[-1]
    if n == 1:
        return torch.ones_like(A)
    rows = []
    for j in range(n):  # adj[j, i] = (-1)^(i+j) det(A without row i, column j)
        entries = []
        for i in range(n):
            keep_r = [r for r in range(n) if r != i]
            keep_c = [c for c in range(n) if c != j]
            minor = torch.stack([torch.stack([A[..., r, c] for c in keep_c], -1) for r in keep_r], -2)
            entries.append(det(minor) if (i + j) % 2 == 0 else -det(minor))
        rows.append(torch.stack(entries, -1))
    return torch.stack(rows, -2)


def inverse(A: Tensor) -> Tensor:
    """``A⁻¹ = adj A / det A``, ``(..., n, n)``."""
    return adjugate(A) / det(A)[..., None, None]


def _small(A: Tensor) -> bool:
    return A.dim() >= 2 and A.shape[-1] == A.shape[-2] and A.shape[-1] <= MAX_N


def _info(A: Tensor) -> Tensor:
    return torch.zeros(A.shape[:-2], dtype=torch.int32)


def _pivots(A: Tensor) -> Tensor:
    return torch.arange(1, A.shape[-1] + 1, dtype=torch.int32).expand(*A.shape[:-1])


def _solve_ex(A: Tensor, B: Tensor, left: bool = True, check_errors: bool = False):
    """``aten._linalg_solve_ex``: ``(X, LU, pivots, info)`` with ``X = A⁻¹ B`` (``B A⁻¹`` when not ``left``)."""
    if not _small(A):
        return NotImplemented
    adj, d = adjugate(A), det(A)
    vector = B.dim() == A.dim() - 1
    if left:
        X = (adj @ B[..., None])[..., 0] if vector else adj @ B
    else:
        X = (B[..., None, :] @ adj)[..., 0, :] if vector else B @ adj
    X = X / (d[..., None] if vector else d[..., None, None])
    return X, A.clone(), _pivots(A), _info(A)


def _inv_ex(A: Tensor, check_errors: bool = False):
    """``aten.linalg_inv_ex``: ``(A⁻¹, info)``."""
    if not _small(A):
        return NotImplemented
    return inverse(A), _info(A)


def _det(A: Tensor):
    """``aten._linalg_det``: ``(det A, LU, pivots)``."""
    if not _small(A):
        return NotImplemented
    return det(A), A.clone(), _pivots(A)


def _cross(a: Tensor, b: Tensor, dim: int = -1) -> Tensor:
    """``aten.linalg_cross``: ``a × b`` along ``dim`` (3 entries)."""
    a, b = torch.broadcast_tensors(a, b)
    a0, a1, a2 = a.unbind(dim)
    b0, b1, b2 = b.unbind(dim)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim)


def _cholesky_ex(A: Tensor, upper: bool = False, check_errors: bool = False):
    """``aten.linalg_cholesky_ex``: ``(L, info)``, ``A = L Lᵀ`` by the Cholesky–Banachiewicz recurrence
    (a matrix that is not positive definite gives NaN: the autodiff filter then names the state)."""
    n = A.shape[-1]
    if A.dim() < 2 or A.shape[-2] != n or n > 12:
        return NotImplemented
    L: list[list[Tensor | None]] = [[None] * n for _ in range(n)]
    zero = torch.zeros_like(A[..., 0, 0])
    for i in range(n):
        for j in range(i + 1):
            s = A[..., i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = torch.sqrt(s) if i == j else s / L[j][j]
    full = torch.stack([torch.stack([L[i][j] if j <= i else zero for j in range(n)], -1) for i in range(n)], -2)
    return (full.transpose(-2, -1) if upper else full), _info(A)


def _check_errors(info: Tensor, api_name: str, is_matrix: bool = True) -> None:
    """``aten._linalg_check_errors``: nothing to check on the formulas (a singular matrix gives inf/NaN)."""
    return None


#: aten op -> its formula (``NotImplemented`` above `MAX_N`: torch's op is kept)
DECOMPOSITIONS: dict[object, Callable[..., object]] = {
    aten._linalg_solve_ex.default: _solve_ex,
    aten.linalg_inv_ex.default: _inv_ex,
    aten._linalg_det.default: _det,
    aten.linalg_cross.default: _cross,
    aten.linalg_cholesky_ex.default: _cholesky_ex,
    aten._linalg_check_errors.default: _check_errors,
}
