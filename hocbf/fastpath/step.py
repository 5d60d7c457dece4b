"""The filter step that the fast path traces: `SafetyFilter.filter`'s arithmetic, without its checks."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from ..params import RunTimeParams
    from ..safety_filter import SafetyFilter


def step_function(source: SafetyFilter, inputs: Sequence[str],
                  params: RunTimeParams | None = None) -> Callable[..., tuple[Tensor, ...]]:
    """``(x, t[, r][, k][, p]) → (u_nom, A, b, h)`` (the arguments named by ``inputs``) exactly as
    `SafetyFilter.filter` computes them; ``k`` (the controller's ``u``) is an input when named, and
    ``p: (1, P)`` holds the run-time ``params`` (read in place of their attributes)."""
    cbfs, residuals, controller, m = list(source.cbfs), list(source.residuals), source.controller, \
        source.system.control_dim

    def step(x: Tensor, t: Tensor, r: Tensor | None, k: Tensor | None, p: Tensor | None) -> tuple[Tensor, ...]:
        if p is None or params is None:
            return rows(x, t, r, k)
        with params.substituted(p[0]):
            return rows(x, t, r, k)

    def rows(x: Tensor, t: Tensor, r: Tensor | None, k: Tensor | None) -> tuple[Tensor, ...]:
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

    names = list(inputs)

    def call(*args: Tensor) -> tuple[Tensor, ...]:
        given = dict(zip(names, args))
        return step(given["x"], given["t"], given.get("r"), given.get("k"), given.get("p"))

    return exact_arity(call, len(names))


def exact_arity(fn: Callable[..., tuple[Tensor, ...]], n: int) -> Callable[..., tuple[Tensor, ...]]:
    """``fn`` as a function of exactly ``n`` positional arguments (``make_fx`` needs the arity)."""
    fns = {2: lambda a, b: fn(a, b), 3: lambda a, b, c: fn(a, b, c), 4: lambda a, b, c, d: fn(a, b, c, d),
           5: lambda a, b, c, d, e: fn(a, b, c, d, e)}
    return fns[n]
