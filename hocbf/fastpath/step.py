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
                  params: RunTimeParams | None = None, functional: bool = False) -> Callable[..., tuple[Tensor, ...]]:
    """``(x, t[, r][, k][, p]) → (u_nom, A, b, h)`` (the arguments named by ``inputs``) exactly as
    `SafetyFilter.filter` computes them; ``k`` (the controller's ``u``) is an input when named, and
    ``p: (1, P)`` holds the run-time ``params`` (read in place of their attributes). ``functional``:
    differentiate graphs of ``f``, ``g`` and ``h`` without views or mutations (`functional_jet`; their
    parameters are then constants: only without ``params``)."""
    cbfs, residuals, controller, m = list(source.cbfs), list(source.residuals), source.controller, \
        source.system.control_dim
    if functional and params is not None:
        raise ValueError("functional user functions bake their parameters: trace them without run-time params")
    jets = [functional_jet(cbf) if functional else cbf.jet for cbf in cbfs]

    def step(x: Tensor, t: Tensor, r: Tensor | None, k: Tensor | None, p: Tensor | None) -> tuple[Tensor, ...]:
        if p is None or params is None:
            return rows(x, t, r, k)
        with params.substituted(p[0]):
            return rows(x, t, r, k)

    def rows(x: Tensor, t: Tensor, r: Tensor | None, k: Tensor | None) -> tuple[Tensor, ...]:
        rows_a, rows_b, values, off = [], [], [], 0
        for cbf, res, jet_of in zip(cbfs, residuals, jets):
            jet = jet_of(x, t)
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


def remainders(source: SafetyFilter, x: Tensor, t: Tensor) -> Tensor | None:
    """The residuals' outputs packed per state as ``[Δ (r), Σ (m), margin]`` per barrier: ``(B, nr)`` (with the
    graph to ``x`` where grad mode is on)."""
    parts = []
    B, m = x.shape[0], source.system.control_dim
    for cbf, res in zip(source.cbfs, source.residuals):
        if res is None:
            continue
        rem = res(x, t)
        r = cbf.relative_degree
        parts.append(rem.delta.to(x) if rem.delta is not None else x.new_zeros(B, r))
        parts.append(rem.sigma.to(x) if rem.sigma is not None else x.new_zeros(B, m))
        parts.append(rem.margin.to(x).reshape(B, 1) if rem.margin is not None else x.new_zeros(B, 1))
    return torch.cat(parts, 1).contiguous() if parts else None


class _Functional:
    """``owner`` with some of its functions replaced (``functions``); every other attribute read through."""

    def __init__(self, owner: object, functions: dict[str, Callable[..., Tensor]]) -> None:
        self._owner = owner
        self.__dict__.update(functions)

    def __getattr__(self, name: str):
        return getattr(self._owner, name)


def functional_graph(fn: Callable[[Tensor, Tensor], Tensor], n: int) -> Callable[[Tensor, Tensor], Tensor]:
    """``fn(x: (1, n), t: (1,))`` as an aten graph without views or mutations (``functionalize``, on fake
    tensors: a Python branch on a value fails): in-place writes into fresh buffers and boolean-mask
    assignments become ``*_scatter`` / ``index_put`` ops, whose derivatives have scalar rules (autodiff of
    the in-place code itself gives ``as_strided`` views of autograd's buffers). Small dense linear algebra
    (``solve``, ``inv``, ``det``, ``cross``, ``cholesky``) becomes elementary ops (`linalg.DECOMPOSITIONS`)."""
    import warnings

    from torch.fx.experimental.proxy_tensor import make_fx

    from .linalg import DECOMPOSITIONS
    from .program import TraceError

    x, t = torch.zeros(1, n, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            gm = make_fx(torch.func.functionalize(lambda x_, t_: fn(x_, t_), remove="mutations_and_views"),
                         tracing_mode="fake", decomposition_table=DECOMPOSITIONS, _allow_non_fake_inputs=True)(x, t)
        except Exception as exc:  # data-dependent control flow, .item(), numpy calls, ...
            raise TraceError(f"{getattr(fn, '__name__', 'a user function')} does not functionalize: "
                             f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from exc
    for node in gm.graph.nodes:  # aten.copy (a write of src into a fresh buffer) has no derivative: src broadcast
        if node.op == "call_function" and node.target is torch.ops.aten.copy.default:
            node.target = _copy
    gm.recompile()
    return gm


def _copy(buffer: Tensor, src: Tensor, non_blocking: bool = False) -> Tensor:
    """Functional ``aten.copy``: ``src`` in ``buffer``'s dtype and shape (differentiable in ``src``)."""
    return src.to(buffer.dtype).expand(buffer.shape).clone()


def functional_jet(cbf) -> Callable[[Tensor, Tensor], object]:
    """``cbf``'s jet (`hocbf.jet.jet_function`) on `functional_graph` of ``f``, ``g`` and ``h`` (one state)."""
    from ..jet import jet_function

    n = cbf.system.state_dim
    system = _Functional(cbf.system, {"f": functional_graph(cbf.system.f, n), "g": functional_graph(cbf.system.g, n)})
    barrier = _Functional(cbf.barrier, {"h": functional_graph(cbf.barrier.h, n)})
    return jet_function(system, barrier, cbf.relative_degree, vector=cbf.q is not None)  # type: ignore[arg-type]


def exact_arity(fn: Callable[..., tuple[Tensor, ...]], n: int) -> Callable[..., tuple[Tensor, ...]]:
    """``fn`` as a function of exactly ``n`` positional arguments (``make_fx`` needs the arity)."""
    names = ", ".join(f"a{i}" for i in range(n))
    return eval(f"lambda {names}: fn({names})", {"fn": fn})  # noqa: S307 - a fixed lambda of n names
