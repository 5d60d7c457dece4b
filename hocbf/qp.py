"""The safety-filter QP: problem, result, infeasibility policy and the `QPBackend` interface.

Every backend solves, for each state ``i`` of a batch,

    u* = argmin ½‖u − k‖²  s.t.  A u >= b,  lb <= u <= ub

and, under the ``slack`` policy, when that QP is infeasible, the relaxed problem

    argmin ½‖u − k‖² + ½ρ‖s‖²  s.t.  A u + s >= b,  s >= 0,  lb <= u <= ub

(the box stays hard). Status codes are per state: `OPTIMAL` or `INFEASIBLE`.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from .errors import ConfigError, InfeasibleError

OPTIMAL = 0
INFEASIBLE = 1

Policy = Literal["slack", "raise"]
POLICIES = ("slack", "raise")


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


@dataclass
class QPResult:
    """Solutions ``u: (B, m)``, ``status: (B,)`` int (OPTIMAL/INFEASIBLE) and ``slack: (B, q)``."""

    u: Tensor
    status: Tensor
    slack: Tensor | None = None

    @property
    def infeasible(self) -> int:
        """How many states of the batch had an infeasible QP."""
        return int((self.status == INFEASIBLE).sum())


class QPBackend(ABC):
    """Solves a batch of safety-filter QPs; returns ``u`` and a status per state.

    Args:
        policy: what to apply when a QP is infeasible: ``"slack"`` (the relaxed QP above)
            or ``"raise"`` (an `InfeasibleError`).
        slack_weight: the penalty ``ρ`` of the relaxed QP.
    """

    name: str = "qp"
    #: the most constraints (rows of A) this backend accepts; None for any number
    max_constraints: int | None = None

    def __init__(self, policy: Policy = "slack", slack_weight: float = 1e6) -> None:
        if policy not in POLICIES:
            raise ConfigError(f"QP policy {policy!r} is not one of {POLICIES}")
        if not slack_weight > 0:
            raise ConfigError(f"slack_weight must be > 0, got {slack_weight}")
        self.policy: Policy = policy
        self.slack_weight = float(slack_weight)

    def __call__(self, problem: QPProblem) -> QPResult:
        """Check the problem, solve it, apply the infeasibility policy."""
        q = problem.num_constraints
        if self.max_constraints is not None and q > self.max_constraints:
            raise ConfigError(
                f"QP backend {self.name!r} takes at most {self.max_constraints} constraint(s), "
                f"got {q}; use solver='piqp', 'daqp' or 'qpsolvers' for several barriers"
            )
        result = self.solve(problem)
        if self.policy == "raise" and result.infeasible:
            bad = torch.nonzero(result.status == INFEASIBLE).flatten()[:10].tolist()
            raise InfeasibleError(
                f"{result.infeasible} of {problem.batch} safety-filter QPs are infeasible "
                f"(states {bad}{'...' if result.infeasible > 10 else ''}); "
                "policy='slack' applies a relaxed QP instead"
            )
        return result

    @abstractmethod
    def solve(self, problem: QPProblem) -> QPResult:
        """Solve every QP of the batch (hard first; the relaxed one where infeasible)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(policy={self.policy!r})"
