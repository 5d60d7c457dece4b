"""The safety-filter QP: problem, result, infeasibility policies and the `QPBackend` interface.

Every backend solves, for each state ``i`` of a batch,

    u* = argmin ½‖u − k‖²  s.t.  A u >= b,  lb <= u <= ub.

Where that QP is infeasible, the policy decides (the box stays hard under every policy). With
``A_n, b_n`` the rows divided by ``‖a_j‖`` (a zero row kept as it is), so that a violation
``s_j = max(0, b_n,j − a_n,j·u)`` is a distance in the units of ``u`` and units cancel:

- ``least-violation`` (default), a lexicographic QP: stage 1 ``min ½‖s‖²`` over ``(u, s)`` with
  ``A_n u + s >= b_n``, ``s >= 0``, the box; stage 2 ``min ½‖u − k‖²`` with the violations held at
  their stage-1 optimum. Stage 1 is solved as the strictly convex relaxed QP below with
  ``ρ = 1/LV_EPS`` (``LV_EPS = 1e-8``, dimensionless), stage 2 as a hard QP.
- ``slack``: ``min ½‖u − k‖² + ½ρ‖s‖²`` with ``A_n u + s >= b_n``, ``s >= 0``, the box; ``ρ`` is
  dimensionless (on the raw rows, the weight of row ``j`` is ``ρ/‖a_j‖²`` in units of 1/[b]²·[u]²).
- ``raise``: an `InfeasibleError`.

Status codes per state: `OPTIMAL` (the hard QP's minimiser), `RELAXED` (the hard QP is infeasible,
the policy's solution is returned), `INFEASIBLE` (the hard QP is infeasible and no solution is
returned: the ``raise`` policy, or a kernel that reports it).

One driver applies the policies for every backend (`QPBackend.__call__`, `QPBackend.least_violation`);
a backend solves a batch of hard-else-relaxed QPs (`QPBackend.solve`). The numpy backends get both
problems in standard form from `hocbf.relax` and implement only ``solve_qp(P, q, G, h, lb, ub)``; the
torch backends (closed form, active set: autograd, any device) and the generated C
(`hocbf.fastpath.dense_qp`) solve them their own way, each tested against this driver.
"""
from __future__ import annotations

import math
import warnings
from abc import ABC, abstractmethod
from dataclasses import dataclass, replace
from typing import Literal

import torch
from torch import Tensor

from .errors import ConfigError, InfeasibleError, NonFiniteError

OPTIMAL = 0
RELAXED = 1
INFEASIBLE = 2

Policy = Literal["least-violation", "slack", "raise"]
POLICIES = ("least-violation", "slack", "raise")
#: stage 1 of ``least-violation`` weighs ½‖u − k‖² by this against ½‖s‖² (dimensionless)
LV_EPS = 1e-8
#: stage 2 relaxes the stage-1 violations by this, relative, so that rounding keeps it feasible
STAGE2_TOL = 1e-12


@dataclass
class QPProblem:
    """A batch of safety-filter QPs; ``A: (B, q, m)``, ``b: (B, q)``, ``u_nom, lb, ub: (B, m)``."""

    u_nom: Tensor
    A: Tensor
    b: Tensor
    lb: Tensor | None = None
    ub: Tensor | None = None

    @property
    def batch(self) -> int:
        return self.u_nom.shape[0]

    @property
    def num_constraints(self) -> int:
        return self.A.shape[1]

    @property
    def control_dim(self) -> int:
        return self.u_nom.shape[1]

    def bounds(self) -> tuple[Tensor, Tensor]:
        """``lb, ub: (B, m)`` in the dtype and device of ``u_nom``, ±inf where none is given."""
        return tuple(torch.full_like(self.u_nom, fill) if bound is None else bound.to(self.u_nom).expand_as(self.u_nom)
                     for bound, fill in ((self.lb, -torch.inf), (self.ub, torch.inf)))  # type: ignore[return-value]


@dataclass
class QPResult:
    """``u: (B, m)``, ``status: (B,)`` int (OPTIMAL/RELAXED/INFEASIBLE), ``violation: (B, q) = max(0, b − A u)`` (0 where OPTIMAL)."""

    u: Tensor
    status: Tensor
    violation: Tensor | None = None

    @property
    def slack(self) -> Tensor | None:
        """Deprecated: `violation` (the slack of the relaxed QP is the violation of each row, ``(B, q)``)."""
        warnings.warn("QPResult.slack is deprecated; use QPResult.violation (the same tensor)", DeprecationWarning,
                      stacklevel=2)
        return self.violation

    @property
    def infeasible(self) -> int:
        """How many states of the batch had an infeasible hard QP (RELAXED or INFEASIBLE)."""
        return int((self.status != OPTIMAL).sum())


#: a row whose largest entry lies in this range has a sum of squares that neither overflows nor underflows
SAFE_ROW = (1e-100, 1e100)


def row_norms(A: Tensor) -> Tensor:
    """``‖a_j‖`` per row, ``(B, q)``; 1 for a zero row. Scaled (``s‖a/s‖``, ``s = max |a_i|``) where the plain
    sum of squares would overflow or underflow, so that a row scaled by any ``S`` keeps its direction."""
    plain = torch.linalg.vector_norm(A, dim=-1)
    big = A.abs().amax(-1) if A.shape[-1] else plain
    odd = (big > 0) & torch.isfinite(big) & ((big < SAFE_ROW[0]) | (big > SAFE_ROW[1]))
    if bool(odd.any()):
        s = torch.where(odd, big, torch.ones_like(big))
        plain = torch.where(odd, s * torch.linalg.vector_norm(A / s[..., None], dim=-1), plain)
    return torch.where(plain > 0, plain, torch.ones_like(plain))


def check_finite(problem: QPProblem) -> None:
    """A `NonFiniteError` naming the first state whose ``k`` or ``A`` is NaN/inf or whose ``b`` is NaN: a NaN
    passes a QP solver as ``u = nan``, or as a box corner that breaks the constraint, with status OPTIMAL."""
    B = problem.batch
    bad = ~(torch.isfinite(problem.u_nom.detach()).all(1) & torch.isfinite(problem.A.detach()).flatten(1).all(1)
            & ~torch.isnan(problem.b.detach()).any(1))
    if bool(bad.any()):
        i = int(torch.nonzero(bad)[0])
        raise NonFiniteError(f"safety-filter QP of state {i} ({int(bad.sum())} of {B}) has NaN/inf data: "
                             f"u_nominal = {problem.u_nom[i].tolist()}, A = {problem.A[i].tolist()}, "
                             f"b = {problem.b[i].tolist()}")


def violation(problem: QPProblem, u: Tensor) -> Tensor:
    """``max(0, b − A u)``, ``(B, q)``."""
    return (problem.b.to(u) - (problem.A.to(u) @ u[..., None])[..., 0]).clamp_min(0.0)


def clip_to_box(problem: QPProblem, u: Tensor) -> Tensor:
    """``u: (B, m)`` clipped to ``lb <= u <= ub`` (the box is hard under every policy; a solver meets it only to
    its tolerance, as the generated C's ``fmin(fmax(u, lb), ub)`` does): the gradient passes where ``u`` is inside."""
    if problem.lb is None and problem.ub is None:
        return u
    lb, ub = problem.bounds()
    return torch.clamp(u, lb.to(u), ub.to(u))


def too_many_rows(solver: QPBackend, q: int) -> str | None:
    """The error for a backend that takes fewer rows than ``q`` (``None`` when it takes them): the one check
    of the row limit, made when a `SafetyFilter` chooses its backend (`hocbf.solver_choice.choose_solver`) and by
    `QPBackend.__call__` for a backend called on its own."""
    limit = getattr(solver, "max_constraints", None)
    if limit is None or q <= limit:
        return None
    return (f"QP backend {getattr(solver, 'name', type(solver).__name__)!r} takes at most {limit} constraint(s), "
            f"got {q}; use solver='auto' (the default: the closed form for one row, 'active-set' for more) or "
            "'active-set', 'daqp', 'piqp', 'qpsolvers'")


#: proximal refinements of least-violation's stage 1 (see `QPBackend.least_violation`; the generated C
#: dense QP takes as many, `hocbf.fastpath.dense_qp.REFINE`): one leaves an O(ε²) error in the violations
REFINE_STEPS = 1


class QPBackend(ABC):
    """Solves a batch of safety-filter QPs; returns ``u``, a status and the violations per state.

    Args:
        policy: what to apply when a QP is infeasible: ``"least-violation"``, ``"slack"`` or
            ``"raise"`` (see the module docstring).
        slack_weight: the dimensionless penalty ``ρ`` of the ``slack`` policy.
    """

    name: str = "qp"
    #: the most constraints (rows of A) this backend accepts; None for any number
    max_constraints: int | None = None
    #: the weight ``ρ = 1/ε`` of stage 1 of ``least-violation`` (an interior-point solver needs less)
    least_violation_weight: float = 1.0 / LV_EPS
    #: whether ``u`` keeps the autograd graph of ``k, A, b`` (the torch backends; a numpy solver does not)
    differentiable: bool = True

    def __init__(self, policy: Policy = "least-violation", slack_weight: float = 1e6) -> None:
        if policy not in POLICIES:
            raise ConfigError(f"QP policy {policy!r} is not one of {POLICIES}")
        if not slack_weight > 0:
            raise ConfigError(f"slack_weight must be > 0, got {slack_weight}")
        self.policy: Policy = policy
        self.slack_weight = float(slack_weight)

    def __call__(self, problem: QPProblem) -> QPResult:
        """Check the problem, solve it on unit-normal rows, apply the infeasibility policy."""
        error = too_many_rows(self, problem.num_constraints)
        if error:
            raise ConfigError(error)
        check_finite(problem)
        norm = row_norms(problem.A)
        unit = replace(problem, A=problem.A / norm[..., None], b=problem.b / norm.to(problem.b))
        if self.policy == "slack":
            result = self.solve(unit, self.slack_weight)
        else:
            result = self.least_violation(unit)
        if self.policy == "raise" and result.infeasible:
            bad = torch.nonzero(result.status != OPTIMAL).flatten()[:10].tolist()
            raise InfeasibleError(
                f"{result.infeasible} of {problem.batch} safety-filter QPs are infeasible "
                f"(states {bad}{'...' if result.infeasible > 10 else ''}); "
                "policy='least-violation' or 'slack' returns a relaxed solution instead"
            )
        status = torch.where(result.status == OPTIMAL, OPTIMAL, RELAXED).to(torch.int64)
        u = clip_to_box(problem, result.u)
        # an optimal u meets its rows to rounding: its violation is 0; else what the clipped u does
        viol = torch.where((status == OPTIMAL)[:, None], 0.0, violation(problem, u))
        return QPResult(u=u, status=status, violation=viol)

    def least_violation(self, problem: QPProblem) -> QPResult:
        """Both stages on unit-normal rows: ``u: (B, m)``, ``status: (B,)`` (stage 1's, where infeasible)."""
        first = self.solve(problem, self.least_violation_weight)
        bad = torch.nonzero(first.status != OPTIMAL).flatten()
        if not bad.numel():
            return first
        u1 = first.u[bad]
        A, b = problem.A[bad].to(u1), problem.b[bad].to(u1)
        pick = lambda t: None if t is None else t.expand_as(problem.u_nom)[bad]  # noqa: E731
        # proximal steps u ← argmin ½‖u − u₁‖² + ρ/2‖s‖²: each shrinks stage 1's O(1/ρ) error in the
        # violation by about 1/ρ, so the held violations are the least ones to rounding
        for _ in range(0 if math.isinf(self.least_violation_weight) else REFINE_STEPS):  # inf: stage 1 is exact
            u1 = self.solve(QPProblem(u1, A, b, pick(problem.lb), pick(problem.ub)), self.least_violation_weight).u.to(u1)
        reached = (A @ u1[..., None])[..., 0]
        scale = 1 + u1.abs().amax(-1, keepdim=True)
        bound = torch.minimum(b, reached)  # a violated row is held at what stage 1 reached
        held = bound - STAGE2_TOL * (scale + bound.abs())
        second = self.solve(QPProblem(problem.u_nom[bad], A, held, pick(problem.lb), pick(problem.ub)),
                            self.slack_weight)
        ok = (second.status == OPTIMAL)[:, None]
        u = first.u.clone()
        u[bad] = torch.where(ok, second.u.to(u1), u1)
        return QPResult(u=u, status=first.status, violation=None)

    @abstractmethod
    def solve(self, problem: QPProblem, slack_weight: float | None = None) -> QPResult:
        """Every QP of the batch: the hard one, else the relaxed one of weight ``slack_weight``
        (``self.slack_weight`` if None) on the rows as given; status `OPTIMAL` or `RELAXED`."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(policy={self.policy!r})"
