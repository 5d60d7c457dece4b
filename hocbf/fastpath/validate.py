"""Validation of a generated kernel against the autodiff filter on seeded sample states."""
from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import copy

import torch
from torch import Tensor

from ..chain import sample_states
from ..qp import OPTIMAL, QPProblem, row_norms, violation
from .network import DenseResidual
from .plan import EXACT_SOLVERS, Kernel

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

    Each output (``u_nominal, a, b, h`` and the fused ``u``) must match to `VALIDATION_TOL`
    relative to ``1 + |autodiff|`` (``1e-5`` for ``u`` against an inexact backend). The user's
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
    box = source.system.bounds(x)
    lb, ub = (None, None) if box is None else (box[0].expand(len(x), m), box[1].expand(len(x), m))
    checks = [("u_nominal", got[:, off["u_nom"]:off["u_nom"] + m], k, VALIDATION_TOL),
              ("a", got[:, off["A"]:off["A"] + q * m], A.reshape(len(x), -1), VALIDATION_TOL),
              ("b", got[:, off["b"]:off["b"] + q], b, VALIDATION_TOL),
              ("h", got[:, off["h"]:off["h"] + q], h, VALIDATION_TOL)]
    if spec.qp is not None:
        exact = getattr(source.solver, "name", "") in EXACT_SOLVERS
        with torch.no_grad():
            ref = _policy_solver(source.solver)(QPProblem(k.to(torch.float64), A, b, lb, ub))
        fused_u = got[:, off["u"]:off["u"] + m]
        feasible = ref.status == OPTIMAL
        checks.append(("u", fused_u[feasible], ref.u[feasible], VALIDATION_TOL if exact else 1e-5))
        if not bool(feasible.all()):
            # relaxed states: the least violation first (the policy's objective), then u. The torch
            # backends solve stage 1 as an ε-regularized KKT system whose conditioning leaves u within
            # ~1e-8 there; the fused dense QP (QR updates) is the more exact of the two
            relaxed = ~feasible
            problem = QPProblem(k.to(torch.float64)[relaxed], A[relaxed], b[relaxed])
            unit = row_norms(problem.A)
            checks.append(("row violation", violation(problem, fused_u[relaxed]) / unit,
                           violation(problem, ref.u[relaxed]) / unit, VALIDATION_TOL))
            checks.append(("u on relaxed states", fused_u[relaxed], ref.u[relaxed], RELAXED_TOL))
    for name, g, w, tol in checks:
        if not g.numel():
            continue
        err = float(((g - w).abs() / (1 + w.abs())).max())
        if not err <= tol:
            return f"its {name} differs from the autodiff filter's by {err:.3g} on sample states"
    return None


#: how close ``u`` must come on relaxed (least-violation) states, whose violations match to `VALIDATION_TOL`
RELAXED_TOL = 1e-6


def _policy_solver(solver):
    """The backend as the kernel applies it: ``raise`` is checked after the (least-violation) solve."""
    if getattr(solver, "policy", None) != "raise":
        return solver
    relaxed = copy.copy(solver)
    relaxed.policy = "least-violation"
    return relaxed
