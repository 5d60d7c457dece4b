"""The result of a fused filter step: a `FilterResult` over one output buffer, and the raise policy."""
from __future__ import annotations

from functools import cached_property

import torch
from torch import Tensor

from ..errors import InfeasibleError
from ..qp import OPTIMAL
from ..safety_filter import FilterResult


class FusedResult(FilterResult):
    """A `FilterResult` whose fields are views of one output buffer, made when first read."""

    def __init__(self, out: Tensor, offsets: dict[str, int], q: int, m: int) -> None:  # noqa: D107
        self._out, self._off, self._q, self._m = out, offsets, q, m

    def _cols(self, name: str, size: int) -> Tensor:
        start = self._off[name]
        return self._out[:, start:start + size]

    @cached_property
    def u(self) -> Tensor:  # type: ignore[override]
        return self._cols("u", self._m)

    @cached_property
    def u_nominal(self) -> Tensor:  # type: ignore[override]
        return self._cols("u_nom", self._m)

    @cached_property
    def status(self) -> Tensor:  # type: ignore[override]
        return self._out[:, self._off["status"]].to(torch.int64)

    @cached_property
    def a(self) -> Tensor:  # type: ignore[override]
        return self._cols("A", self._q * self._m).view(-1, self._q, self._m)

    @cached_property
    def b(self) -> Tensor:  # type: ignore[override]
        return self._cols("b", self._q)

    @cached_property
    def h(self) -> Tensor:  # type: ignore[override]
        return self._cols("h", self._q)

    @cached_property
    def slack(self) -> Tensor:  # type: ignore[override]
        return self._cols("slack", self._out.shape[1] - self._off["slack"])


def raise_if_infeasible(status: Tensor, B: int) -> None:
    """The `QPBackend` ``raise`` policy on a fused result."""
    bad = torch.nonzero(status != OPTIMAL).flatten()
    if bad.numel():
        n = bad.numel()
        raise InfeasibleError(
            f"{n} of {B} safety-filter QPs are infeasible (states {bad[:10].tolist()}{'...' if n > 10 else ''}); "
            "policy='least-violation' or 'slack' returns a relaxed solution instead")
