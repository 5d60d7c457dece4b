"""The filter step that the fast path traces: `SafetyFilter.filter`'s arithmetic, without its checks."""
from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from ..safety_filter import SafetyFilter


def step_function(source: SafetyFilter, traced_controller: bool) -> Callable[..., tuple[Tensor, ...]]:
    """``(x, t[, r][, k]) → (u_nom, A, b, h)`` exactly as `SafetyFilter.filter` computes them;
    ``k`` (the controller's ``u``) is an input unless ``traced_controller``."""
    cbfs, residuals, controller, m = list(source.cbfs), list(source.residuals), source.controller, \
        source.system.control_dim

    def step(x: Tensor, t: Tensor, r: Tensor | None, k: Tensor | None) -> tuple[Tensor, ...]:
        rows_a, rows_b, values, off = [], [], [], 0
        for cbf, res in zip(cbfs, residuals):
            jet = cbf.jet(x, t)
            corrected, margin = jet, None
            if res is not None:
                rd = cbf.relative_degree
                corrected = jet.corrected(r[:, off:off + rd], r[:, off + rd:off + rd + m])
                margin = r[:, off + rd + m]
                off += rd + m + 1
            a, b, h = cbf.block(*cbf.row_from_jet(corrected, margin), jet)
            rows_a.append(a), rows_b.append(b), values.append(h)
        u = controller(x, t) if k is None else k
        return u, torch.cat(rows_a, 1), torch.cat(rows_b, 1), torch.cat(values, 1)

    # make_fx needs the exact arity
    if any(res is not None for res in residuals):
        return (lambda x, t, r: step(x, t, r, None)) if traced_controller else (lambda x, t, r, k: step(x, t, r, k))
    return (lambda x, t: step(x, t, None, None)) if traced_controller else (lambda x, t, k: step(x, t, None, k))
