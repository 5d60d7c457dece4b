"""`SafetyFilter`: nominal controller + HOCBF constraints (+ residuals) + a QP backend → ``u``."""
from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .chain import HOCBF
from .controller import Controller
from .errors import ConfigError, ShapeError
from .qp import QPBackend, QPProblem
from .residual import ResidualModel
from .system import System, check_batch


@dataclass
class FilterResult:
    """One filter step: ``u, u_nominal: (B, m)``, ``status: (B,)``, ``a: (B, q, m)``,
    ``b: (B, q)``, ``h: (B, q)`` (the barriers' values), ``slack: (B, q)`` or ``None``."""

    u: Tensor
    u_nominal: Tensor
    status: Tensor
    a: Tensor
    b: Tensor
    h: Tensor
    slack: Tensor | None = None


class SafetyFilter:
    """``u* = argmin ½‖u − k(x, t)‖²`` s.t. one HOCBF row per barrier and the system's input box.

    Args:
        system: the model the filter believes (nominal); its ``control_bounds`` give the box.
        cbfs: the HOCBFs (each built on ``system``).
        controller: the nominal controller ``k``.
        solver: a `QPBackend` or a registered solver name (``"closed-form"``, ``"piqp"``, …).
        residuals: one `ResidualModel` (or ``None``) per HOCBF.
        policy: the infeasibility policy when ``solver`` is a name (``"slack"`` or ``"raise"``).
        fast: run the step as generated code (`hocbf.fastpath.FastFilter`, traced on first use),
            equal to the autodiff filter to rounding; it falls back to autodiff where it cannot.
    """

    def __init__(self, system: System, cbfs: HOCBF | Sequence[HOCBF], controller: Controller,
                 solver: str | QPBackend = "closed-form",
                 residuals: ResidualModel | Sequence[ResidualModel | None] | None = None,
                 policy: str = "slack", fast: bool = False) -> None:
        self.system = system
        self.cbfs = [cbfs] if isinstance(cbfs, HOCBF) else list(cbfs)
        if not self.cbfs:
            raise ConfigError("SafetyFilter needs at least one HOCBF")
        for cbf in self.cbfs:
            if not isinstance(cbf, HOCBF):
                raise ConfigError(f"SafetyFilter takes HOCBF objects (e.g. HOCBF.exponential(barrier, system, K)), "
                                  f"got {type(cbf).__name__}")
            if cbf.system.control_dim != system.control_dim:
                raise ConfigError(f"{cbf} has control_dim {cbf.system.control_dim}, the system {system.control_dim}")
        self.controller = controller
        if isinstance(solver, str):
            from .registry import make_solver

            solver = make_solver(solver, policy=policy)
        self.solver: QPBackend = solver
        self.residuals = self._check_residuals(residuals)
        self.fast = bool(fast)
        self._fast_filter = None

    def _check_residuals(self, residuals) -> list[ResidualModel | None]:
        if residuals is None:
            return [None] * len(self.cbfs)
        if isinstance(residuals, ResidualModel):
            residuals = [residuals]
        residuals = list(residuals)
        if len(residuals) != len(self.cbfs):
            raise ConfigError(f"SafetyFilter got {len(residuals)} residual(s) for {len(self.cbfs)} HOCBF(s)")
        for cbf, res in zip(self.cbfs, residuals):
            if res is not None and res.relative_degree != cbf.relative_degree:
                raise ConfigError(f"residual for {cbf.barrier.name} has relative degree {res.relative_degree}, "
                                  f"the HOCBF {cbf.relative_degree}")
        return residuals

    def with_residuals(self, residuals: Sequence[ResidualModel | None] | None) -> SafetyFilter:
        """The same filter with other residuals."""
        return SafetyFilter(self.system, self.cbfs, self.controller, self.solver, residuals, fast=self.fast)

    def compiled(self):
        """The `hocbf.fastpath.FastFilter` of this filter (traced on first call, kept after)."""
        if self._fast_filter is None:
            from .fastpath import FastFilter

            self._fast_filter = FastFilter(self)
        return self._fast_filter

    def constraints(self, x: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Stacked rows ``A: (B, q, m)``, ``b: (B, q)`` and barrier values ``h: (B, q)``."""
        if self.fast and isinstance(x, Tensor) and isinstance(t, Tensor):  # it checks shapes, else autodiff
            return self.compiled().constraints(x, t)
        return self._constraints_autodiff(x, t)

    def _constraints_autodiff(self, x: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        check_batch(self.system, x, t)
        rows_a, rows_b, values = [], [], []
        for cbf, res in zip(self.cbfs, self.residuals):
            jet = cbf.jet(x, t)
            corrected, margin = cbf._corrected(jet, x, t, res)
            a, b = cbf.constraint_from_jet(corrected, margin, x, nominal=jet)
            rows_a.append(a), rows_b.append(b), values.append(jet.values[:, 0])
        return torch.stack(rows_a, 1), torch.stack(rows_b, 1), torch.stack(values, 1)

    def filter(self, x: Tensor, t: Tensor) -> FilterResult:
        """Filter a batch ``x: (B, n)``, ``t: (B,)``."""
        if self.fast and isinstance(x, Tensor) and isinstance(t, Tensor):  # it checks shapes, else autodiff
            return self.compiled().filter(x, t)
        return self._filter_autodiff(x, t)

    def _filter_autodiff(self, x: Tensor, t: Tensor) -> FilterResult:
        check_batch(self.system, x, t)
        u_nom = self.controller(x, t)
        B, m = x.shape[0], self.system.control_dim
        if tuple(u_nom.shape) != (B, m):
            raise ShapeError(f"controller {self.controller.name} returned {tuple(u_nom.shape)}, expected {(B, m)}")
        A, b, h = self._constraints_autodiff(x, t)
        box = self.system.bounds(x)
        lb, ub = (None, None) if box is None else (box[0].expand(B, m), box[1].expand(B, m))
        result = self.solver(QPProblem(u_nom, A, b, lb, ub))
        return FilterResult(result.u, u_nom, result.status, A, b, h, result.slack)

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        """The filtered input ``(B, m)``."""
        return self.filter(x, t).u

    def fused_step(self, system: System, dt: float):
        """With ``fast``, the filter and one RK4 step of ``system`` fused (for `simulate`); else ``None``."""
        return self.compiled().fused_step(system, dt) if self.fast else None

    def check_start(self, x0: Tensor, t0: Tensor) -> None:
        """Warn when a start lies outside ``∩ C_j`` (some ``ψ_j < 0``), naming it."""
        for cbf, res in zip(self.cbfs, self.residuals):
            psi = cbf.psi(x0, t0, res)
            bad = psi < 0
            if bool(bad.any()):
                i, j = (int(v) for v in torch.nonzero(bad)[0])
                warnings.warn(
                    f"{int(bad.any(1).sum())} start(s) lie outside the HOCBF sets of {cbf.barrier.name}: "
                    f"e.g. start {i} has psi_{j} = {float(psi[i, j]):.3g} < 0; the filter may be conservative "
                    "or infeasible there (HOCBF.for_initial_set picks c_j for a start set)",
                    stacklevel=2)

    def __repr__(self) -> str:
        fast = ", fast=True" if self.fast else ""
        return f"SafetyFilter({self.cbfs}, controller={self.controller.name}, solver={self.solver}{fast})"
