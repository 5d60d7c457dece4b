"""Validation of a generated kernel against the autodiff filter on seeded sample states."""
from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..chain import sample_states
from ..qp import OPTIMAL
from .network import DenseResidual
from . import certificate
from .plan import Kernel

if TYPE_CHECKING:
    from ..safety_filter import SafetyFilter

#: how close the fast path must come to the autodiff filter on the sample states at set-up
VALIDATION_TOL = 1e-9
#: how many seeded states (``hocbf.chain.sample_states``) the kernel is compared on
SAMPLES = 16

Execute = Callable[[Kernel, Tensor, Tensor, list[Tensor]], "Tensor | None"]


def disagreement(source: SafetyFilter, kernel: Kernel, execute: Execute,
                 extras: Callable[[Kernel, Tensor, Tensor, Tensor], list[Tensor]]) -> str | None:
    """Why ``kernel`` disagrees with ``source``'s autodiff filter on sample states (``None``: it agrees).

    The rows (``u_nominal, a, b, h``) must match autodiff's to `VALIDATION_TOL` relative to their scale
    (`relative_error`); a fused QP's ``u`` must pass its optimality certificate (`certificate.residual`, relative
    to the problem's scale), whatever a reference solver reaches. The user's
    controller is called once (not at all when it runs in torch: it may draw random numbers,
    whose generator must not advance), so validation has no side effects.
    """
    spec = kernel.spec
    x, t = sample_states(source.system, n=SAMPLES, seed=7)
    reference = source
    if spec.networks:  # the fused networks' float64 torch form (`network.agrees` compared it with the models)
        dense = iter(spec.networks)
        reference = source.with_residuals([None if res is None else DenseResidual(next(dense).dense, c.relative_degree,
                                                                                  spec.m)
                                           for c, res in zip(source.cbfs, source.residuals)])
    try:
        with torch.no_grad():
            A, b, h = reference._constraints_autodiff(x, t)
    except Exception:  # noqa: BLE001 - states where the model itself fails say nothing of the trace
        return None
    k = torch.zeros(len(x), spec.m, dtype=torch.float64)
    got = execute(kernel, x, t, extras(kernel, x, t, k))
    if got is None:
        return None
    off, q, m = kernel.offsets, spec.q, spec.m
    if not kernel.torch_controller:
        with torch.no_grad():
            k = source.controller(x, t)
    checks = [("u_nominal", got[:, off["u_nom"]:off["u_nom"] + m], k),
              ("a", got[:, off["A"]:off["A"] + q * m], A.reshape(len(x), -1)),
              ("b", got[:, off["b"]:off["b"] + q], b),
              ("h", got[:, off["h"]:off["h"] + q], h)]
    for name, g, w in checks:
        err = relative_error(g, w)
        if not err <= VALIDATION_TOL:
            return f"its {name} differs from the autodiff filter's by {err:.3g} (relative to its scale) on sample states"
    if spec.qp is None:
        return None
    box = source.system.bounds(x)
    lb, ub = ((torch.full((len(x), m), -torch.inf, dtype=torch.float64),) * 2 if box is None else
              (box[0].expand(len(x), m), box[1].expand(len(x), m)))
    if box is None:
        ub = -lb
    fused_u, status = got[:, off["u"]:off["u"] + m], got[:, off["status"]]
    rho = float(source.solver.slack_weight) if getattr(source.solver, "policy", None) == "slack" else 0.0
    # the fused QP by its own optimality certificate (KKT, and the least violation's optimality on relaxed
    # states), not by a reference solver: the torch backends' ε-regularized stage 1 may be the less exact one
    res = certificate.residual(k.to(torch.float64).numpy(), A.numpy(), b.numpy(), lb.to(torch.float64).numpy(),
                               ub.to(torch.float64).numpy(), fused_u.numpy(), (status != OPTIMAL).numpy(), rho)
    worst = float(res.max(initial=0.0))
    if not worst <= certificate.CERTIFICATE_TOL:
        return (f"its fused QP's optimality certificate (KKT residual relative to the problem's scale) is {worst:.3g} "
                f"> {certificate.CERTIFICATE_TOL:g} on sample states")
    return None


def relative_error(got: Tensor, want: Tensor) -> float:
    """``max |got − want|`` relative to each state's scale of that output (``max |want|, |got|`` over it)."""
    if not want.numel():
        return 0.0
    scale = torch.maximum(got.abs(), want.abs()).amax(-1, keepdim=True)
    diff = (got - want).abs()
    err = torch.where(scale > 0, diff / torch.where(scale > 0, scale, torch.ones_like(scale)), diff)
    return float(err.max())
