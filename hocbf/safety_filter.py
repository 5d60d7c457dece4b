"""`SafetyFilter`: nominal controller + HOCBF constraints (+ residuals) + a QP backend → ``u``."""
from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from typing import Literal, Union

import numpy as np
import torch
from torch import Tensor

from .chain import HOCBF
from .accelerator import DEFAULT_ACCELERATOR, CompiledStep, FusedRollout
from .controller import Controller, as_controller
from .errors import ConfigError, NonFiniteError, ShapeError
from .params import PARAMS_LOCK, RunTimeParams
from .qp import QPBackend, QPProblem, QPResult
from .registry import plugins
from .residual import ResidualModel
from .solver_choice import choose_solver
from .system import System, check_batch

#: ``SafetyFilter(fast=...)``: ``"auto"``, ``True`` or ``False``
FastMode = Union[bool, Literal["auto"]]


@dataclass
class FilterResult:
    """One filter step: ``u, u_nominal: (B, m)``, ``status: (B,)``, ``a: (B, q, m)``,
    ``b: (B, q)``, ``h: (B, q)`` (the barriers' values), ``slack: (B, q)`` or ``None``.

    The q columns are the filter's rows in order, named by `SafetyFilter.row_names` (a vector
    barrier gives several: ``box[x_max]``)."""

    u: Tensor
    u_nominal: Tensor
    status: Tensor
    a: Tensor
    b: Tensor
    h: Tensor
    slack: Tensor | None = None


class SafetyFilter:
    """``u* = argmin ½‖u − k‖²`` s.t. one HOCBF row per barrier (q for a vector barrier) and the system's input box.

    ``k`` is the controller's ``k(x, t)``, or the ``u_nominal`` given to `filter` (a policy's
    action, a joystick): the controller may then be ``None``.

    Args:
        system: the model the filter believes (nominal); its ``control_bounds`` give the box.
        cbfs: the HOCBFs (each built on ``system``).
        controller: the nominal controller ``k`` (``None``: every call passes ``u_nominal``).
        solver: ``"auto"`` (the closed form for one row, ``active-set`` for more, see
            `hocbf.solver_choice`), a registered solver name (``"closed-form"``, ``"daqp"``, …)
            or a `QPBackend` instance.
        residuals: one `ResidualModel` (or ``None``) per HOCBF.
        policy: the infeasibility policy (``"slack"``, ``"raise"``) of a solver given by name
            (``None``: the backend's default); with an instance it must equal the instance's.
        fast: ``"auto"``: the step runs as generated code (the ``"fast"`` accelerator,
            `hocbf.fastpath`) wherever it agrees with autodiff to 1e-9 on sample states, else
            autodiff with one `FastPathWarning` saying why. The engine is chosen once, on the
            first call (or `describe`, or `simulate`): traced, validated and built then, so every
            call's answer comes from the same engine, whatever the call history; ``True``: the
            same, and an error when no accelerator is registered; ``False``: autodiff only.
    """

    def __init__(self, system: System, cbfs: HOCBF | Sequence[HOCBF], controller: Controller | None = None,
                 solver: str | QPBackend = "auto",
                 residuals: ResidualModel | Sequence[ResidualModel | None] | None = None,
                 policy: str | None = None, fast: FastMode = "auto") -> None:
        self.system = system
        self.cbfs = [cbfs] if isinstance(cbfs, HOCBF) else list(cbfs)
        if not self.cbfs:
            raise ConfigError("SafetyFilter needs at least one HOCBF")
        for cbf in self.cbfs:
            if not isinstance(cbf, HOCBF):
                raise ConfigError(f"SafetyFilter takes HOCBF objects (e.g. HOCBF.exponential(barrier, system, K)), "
                                  f"got {type(cbf).__name__}")
            if cbf.system.control_dim != system.control_dim or cbf.system.state_dim != system.state_dim:
                raise ConfigError(f"{cbf} is built on {cbf.system.name} (state_dim {cbf.system.state_dim}, control_dim "
                                  f"{cbf.system.control_dim}), the filter's system {system.name} has state_dim "
                                  f"{system.state_dim}, control_dim {system.control_dim}: build the HOCBF on the "
                                  "filter's system")
        if fast not in (True, False, "auto") or (fast != "auto" and not isinstance(fast, bool)):
            raise ConfigError(f"SafetyFilter fast must be 'auto', True or False, got {fast!r}")
        self.controller = None if controller is None else as_controller(controller)
        self.solver: QPBackend
        #: the names of the constraint rows (the columns of ``A``, ``b``, ``h``): a vector barrier gives several
        self.row_names: list[str] = [name for cbf in self.cbfs for name in cbf.row_names]
        self.solver, self.solver_reason = choose_solver(solver, policy, len(self.row_names), system.control_dim,
                                                        system.control_bounds is not None)
        self.residuals = self._check_residuals(residuals)
        self.fast: FastMode = fast
        self._step: CompiledStep | None = None
        self._tick = None  # the compiled step's one-state call (`step`), when it has one
        #: whether a barrier or the controller declares run-time parameters (then calls hold `PARAMS_LOCK`)
        self._runtime = RunTimeParams.of(self)  # which attributes are parameters (their values are read anew)
        self._has_params = bool(self._runtime)
        #: `step`'s last status (`hocbf.qp`: 0 optimal, 1 relaxed, 2 infeasible) and how many of its calls relaxed
        self.last_status: int | None = None
        self.relaxed_steps = 0

    def _check_residuals(self, residuals) -> list[ResidualModel | None]:
        if residuals is None:
            return [None] * len(self.cbfs)
        if isinstance(residuals, ResidualModel):
            residuals = [residuals]
        residuals = list(residuals)
        if len(residuals) != len(self.cbfs):
            raise ConfigError(f"SafetyFilter got {len(residuals)} residual(s) for {len(self.cbfs)} HOCBF(s)")
        for cbf, res in zip(self.cbfs, residuals):
            if res is not None and cbf.q is not None:
                raise ConfigError(f"residual for the vector barrier {cbf.barrier.name} ({cbf.q} rows): residuals "
                                  "correct scalar barriers only; pass None for it, or split its rows into barriers")
            if res is not None and res.relative_degree != cbf.relative_degree:
                raise ConfigError(f"residual for {cbf.barrier.name} has relative degree {res.relative_degree}, "
                                  f"the HOCBF {cbf.relative_degree}")
        return residuals

    def with_residuals(self, residuals: Sequence[ResidualModel | None] | None) -> SafetyFilter:
        """The same filter with other residuals."""
        return SafetyFilter(self.system, self.cbfs, self.controller, self.solver, residuals, fast=self.fast)

    # run-time parameters (`hocbf.params`) -----------------------------------------------------
    def runtime_params(self) -> dict[str, Tensor]:
        """The barriers' and controller's run-time parameters (``"moving-circle.center"``, ...) and their values."""
        return RunTimeParams.of(self).values()

    def update(self, values: dict[str, object] | None = None, /, **named: object) -> SafetyFilter:
        """Set run-time parameters, e.g. ``update({"moving-circle.center": (x, y)})`` (or keyword arguments
        where the key is a name); the next call uses them, generated code included, without retracing."""
        RunTimeParams.of(self).set({**(values or {}), **named})
        return self

    # the compiled step (through the `hocbf.accelerator` seam) -------------------------------------
    def compiled(self) -> CompiledStep | None:
        """The accelerator's compiled step of this filter (made on first call, kept after);
        ``None`` with ``fast=False`` or, under ``"auto"``, when no accelerator is registered."""
        if self.fast is False:
            return None
        if self._step is None:
            found = plugins("accelerators").get(DEFAULT_ACCELERATOR)
            if found is None:
                if self.fast is True:
                    raise ConfigError(f"SafetyFilter(fast=True) needs the {DEFAULT_ACCELERATOR!r} accelerator: "
                                      "reinstall hocbf (pip install -e .), whose entry point hocbf.accelerators "
                                      "declares it, or hocbf.register('accelerators', ...) one")
                return None
            self._step = found.load()(self, self.fast is True)
        return self._step

    def describe(self) -> str:
        """What runs, and why: the rows (generated code or autodiff) and the QP (fused or which backend)."""
        step = self.compiled()
        if step is not None:
            text = step.describe()
        else:
            why = "fast=False" if self.fast is False else "no accelerator registered"
            text = (f"rows: autodiff (torch.func) ({why}); QP: backend {self.solver.name!r} in torch "
                    f"({self.solver_reason})")
        fast = getattr(step, "gradient_path", lambda: None)() if step is not None else None
        grads = fast if fast is not None else (
            f"none: backend {self.solver.name!r} is numpy (a call that asks for one is an error)"
            if not getattr(self.solver, "differentiable", True) else f"autodiff through backend {self.solver.name!r}")
        return f"{text}; gradients (where x, u_nominal, a run-time parameter or a residual's weight requires grad): {grads}"

    def _accelerated(self, x: Tensor, t: Tensor, u_nominal: Tensor | None, solve: bool) -> FilterResult | None:
        """The compiled step's result, or ``None`` where autodiff runs."""
        if self.fast is False or not (isinstance(x, Tensor) and isinstance(t, Tensor)):
            return None  # the compiled step checks shapes and dtypes itself, else autodiff
        step = self.compiled()
        return None if step is None else step.run(x, t, u_nominal, solve)

    def _accelerated_grad(self, x: Tensor, t: Tensor, u_nominal: Tensor | None) -> FilterResult | None:
        """The compiled step's differentiable result (its generated VJP and the QP's adjoint), or ``None``."""
        if self.fast is False:
            return None
        run = getattr(self.compiled(), "run_differentiable", None)
        return None if run is None else run(x, t, u_nominal)

    # the filter --------------------------------------------------------------------------------
    def constraints(self, x: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Stacked rows ``A: (B, q, m)``, ``b: (B, q)`` and barrier values ``h: (B, q)``."""
        result = self._accelerated(x, t, None, solve=False) if self.controller is not None else None
        if result is not None:
            return result.a, result.b, result.h
        return self._constraints_autodiff(x, t)

    def _constraints_autodiff(self, x: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        check_batch(self.system, x, t)
        with PARAMS_LOCK:  # torch.func's forward AD levels are process-global: one autodiff jet at a time
            return self._rows_autodiff(x, t)

    def _rows_autodiff(self, x: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        rows_a, rows_b, values = [], [], []
        for cbf, res in zip(self.cbfs, self.residuals):
            jet = cbf.jet(x, t)
            corrected, margin = cbf._corrected(jet, x, t, res)
            a, b, h = cbf.block(*cbf.constraint_from_jet(corrected, margin, x, nominal=jet), jet)
            rows_a.append(a), rows_b.append(b), values.append(h)
        return torch.cat(rows_a, 1), torch.cat(rows_b, 1), torch.cat(values, 1)

    def filter(self, x: Tensor, t: Tensor, u_nominal: Tensor | None = None,
               params: Mapping[str, object] | None = None) -> FilterResult:
        """Filter a batch ``x: (B, n)``, ``t: (B,)``; ``u_nominal: (B, m)`` replaces the controller's ``k``;
        ``params`` (``{name: value}``, each value shared by the batch) are run-time parameters for this call
        only: the filter's stored ones (`update`) are unchanged after it."""
        if params is not None or self._has_params:
            with PARAMS_LOCK:  # thread-safe: see hocbf.params (a filter without run-time parameters takes no lock)
                if params is None:
                    return self._filter(x, t, u_nominal)
                with RunTimeParams.of(self).applied(params):
                    return self._filter(x, t, u_nominal)
        return self._filter(x, t, u_nominal)

    def _filter(self, x: Tensor, t: Tensor, u_nominal: Tensor | None) -> FilterResult:
        if self.wants_grad(x, u_nominal):
            result = self._accelerated_grad(x, t, u_nominal)
            if result is not None:
                return result
            self.check_differentiable(x, u_nominal)
            return self._filter_autodiff(x, t, u_nominal)
        result = self._accelerated(x, t, u_nominal, solve=True)
        return result if result is not None else self._filter_autodiff(x, t, u_nominal)

    def wants_grad(self, x: Tensor, u_nominal: Tensor | None = None) -> bool:
        """Whether a call must keep the graph to ``u``: grad mode is on and ``x``, ``u_nominal``, a run-time
        parameter or a residual's weight requires grad. Then the compiled step's differentiable path runs (its
        generated VJP and the fused QP's adjoint), else the autodiff filter, whose backend must be a torch one
        (`check_differentiable`). A trained residual is frozen (`train_residuals`, `load_residuals`): it is a
        constant of the filter until its owner unfreezes it (``model.requires_grad_(True)``)."""
        if not torch.is_grad_enabled():
            return False
        return bool(self.trained_residuals() or getattr(x, "requires_grad", False)
                    or getattr(u_nominal, "requires_grad", False) or (self._has_params and self._runtime.requires_grad()))

    def trained_residuals(self) -> list[int]:
        """The indices of the residuals whose weights require grad (a trained one is frozen: none)."""
        return [i for i, res in enumerate(self.residuals)
                if res is not None and any(w.requires_grad for w in res.parameters())]

    def check_differentiable(self, x: Tensor, u_nominal: Tensor | None = None) -> None:
        """A `ConfigError` naming what asked for a gradient where the autodiff filter's backend solves in numpy
        (a numpy backend gives none: never a silently detached ``u``)."""
        if getattr(self.solver, "differentiable", True):
            return
        asked = [name for name, v in (("x", x), ("u_nominal", u_nominal)) if getattr(v, "requires_grad", False)]
        asked += self._runtime.requiring_grad() + [f"residual {i}'s weights" for i in self.trained_residuals()]
        raise ConfigError(f"a gradient of u is asked for ({', '.join(asked)} requires grad), but backend "
                          f"{self.solver.name!r} solves in numpy and gives none here: use solver='active-set' or "
                          "'closed-form' (torch, differentiable), or call under torch.no_grad() (where the QP is "
                          "fused in the generated code, its adjoint gives the gradient whatever the backend)")

    def nominal(self, x: Tensor, t: Tensor, u_nominal: Tensor | None = None) -> Tensor:
        """``k``: the given ``u_nominal`` or the controller's, checked to be ``(B, m)``."""
        B, m = x.shape[0], self.system.control_dim
        if u_nominal is None:
            if self.controller is None:
                raise ConfigError("SafetyFilter has no controller: pass u_nominal=(B, m) to filter/__call__")
            u_nominal, what = self.controller(x, t), f"controller {self.controller.name} returned"
        else:
            what = "u_nominal has shape"
        if not isinstance(u_nominal, Tensor) or tuple(u_nominal.shape) != (B, m):
            shape = tuple(u_nominal.shape) if isinstance(u_nominal, Tensor) else type(u_nominal).__name__
            raise ShapeError(f"{what} {shape}, expected {(B, m)} (B states, m = {m} controls)")
        # a non-finite state is the barriers' to name (its rows); here only a NaN k at a finite state
        finite = torch.isfinite(u_nominal.detach()).all(1) | ~torch.isfinite(x.detach()).all(1)
        if not bool(finite.all()):
            i = int(torch.nonzero(~finite)[0])
            who = "u_nominal" if what.startswith("u_nominal") else f"controller {self.controller.name}"  # type: ignore[union-attr]
            raise NonFiniteError(f"{who} is NaN/inf at state {i} ({int((~finite).sum())} of {B}): "
                                 f"{u_nominal[i].tolist()} at x = {x[i].tolist()}; the filter needs a finite nominal "
                                 "input (a NaN passes the QP as NaN or as a box corner that breaks the constraint)")
        return u_nominal

    def solve(self, u_nom: Tensor, A: Tensor, b: Tensor, x: Tensor) -> QPResult:
        """The filter's backend on rows ``A: (B, q, m)``, ``b: (B, q)`` with the box at ``x``."""
        problem = self.system.bounds(x)
        B, m = u_nom.shape
        lb, ub = (None, None) if problem is None else (problem[0].expand(B, m), problem[1].expand(B, m))
        return self.solver(QPProblem(u_nom, A, b, lb, ub))  # its row limit was checked when the filter was built

    def _filter_autodiff(self, x: Tensor, t: Tensor, u_nominal: Tensor | None = None) -> FilterResult:
        check_batch(self.system, x, t)
        u_nom = self.nominal(x, t, u_nominal)
        A, b, h = self._constraints_autodiff(x, t)
        result = self.solve(u_nom, A, b, x)
        return FilterResult(result.u, u_nom, result.status, A, b, h, result.violation)

    def __call__(self, x: Tensor, t: Tensor, u_nominal: Tensor | None = None,
                 params: Mapping[str, object] | None = None) -> Tensor:
        """The filtered input ``(B, m)`` (``params``: run-time parameters for this call only, see `filter`)."""
        return self.filter(x, t, u_nominal, params).u

    def step(self, x, t: float = 0.0, u_nominal=None, out: np.ndarray | None = None) -> np.ndarray:
        """One state ``x: (n,)`` at time ``t`` → ``u: (m,)`` as numpy (into ``out: (m,)`` when given): a control
        loop's tick. ``x`` and ``u_nominal: (m,)`` may be numpy arrays, sequences or tensors. On the generated
        path it runs the kernel on buffers the filter keeps (no torch op); elsewhere it calls `filter` on a batch
        of one, with the same answer. No gradients (use `filter`). The QP's status is in ``last_status``; a
        relaxed state is counted in ``relaxed_steps`` (``policy="raise"``: an `InfeasibleError`)."""
        with PARAMS_LOCK:  # the tick's buffers are the filter's own, and run-time parameters are read in place
            tick = self._tick if self.fast is not False else None
            if tick is None and self.fast is not False:
                tick = self._tick = getattr(self.compiled(), "tick", None)
            ran = tick(x, t, u_nominal, out) if tick is not None else None
            u, status = ran if ran is not None else self._step_batch(x, t, u_nominal, out)
            self.last_status = status
            if status:
                self.relaxed_steps += 1
            return u

    def _step_batch(self, x, t: float, u_nominal, out: np.ndarray | None) -> tuple[np.ndarray, int]:
        """`step` through `filter` on a batch of one: ``u: (m,)`` and the status."""
        n, m = self.system.state_dim, self.system.control_dim
        given = [("x", x, n)] + ([] if u_nominal is None else [("u_nominal", u_nominal, m)])
        batch = []
        for name, value, size in given:
            try:
                value = torch.as_tensor(np.asarray(value.detach().cpu() if isinstance(value, Tensor) else value,
                                                   dtype=np.float64))
            except (TypeError, ValueError) as exc:
                raise ShapeError(f"step takes {name} as {size} numbers (one state, shape ({size},)), got "
                                 f"{type(value).__name__}: {exc}") from None
            if value.numel() != size:
                raise ShapeError(f"step takes {name} of {size} numbers (one state, shape ({size},)), got "
                                 f"shape {tuple(value.shape)}")
            batch.append(value.reshape(1, size))
        with torch.no_grad():
            result = self.filter(batch[0], torch.full((1,), float(t), dtype=torch.float64),
                                 batch[1] if u_nominal is not None else None)
        u, status = result.u[0].numpy(), int(result.status[0])
        if out is None:
            return u.copy(), status
        out[...] = u
        return out, status

    def fused_step(self, system: System, dt: float) -> FusedRollout | None:
        """The filter and one RK4 step of ``system`` fused by the accelerator (for `simulate`); else ``None``."""
        step = self.compiled() if self.controller is not None else None
        return None if step is None else step.fused_step(system, dt)

    def check_start(self, x0: Tensor, t0: Tensor) -> None:
        """Warn when a start lies outside ``∩ C_j`` (some ``ψ_j < 0``), naming it (and the row)."""
        for cbf, res in zip(self.cbfs, self.residuals):
            psi = cbf.psi(x0, t0, res).reshape(x0.shape[0], cbf.rows, cbf.relative_degree)
            bad = psi < 0
            for row, name in enumerate(cbf.row_names):
                if bool(bad[:, row].any()):
                    i, j = (int(v) for v in torch.nonzero(bad[:, row])[0])
                    warnings.warn(
                        f"{int(bad[:, row].any(1).sum())} start(s) lie outside the HOCBF sets of {name}: "
                        f"e.g. start {i} has psi_{j} = {float(psi[i, row, j]):.3g} < 0; the filter may be conservative "
                        "or infeasible there (HOCBF.for_initial_set picks c_j for a start set)",
                        stacklevel=2)

    def label(self) -> str:
        """A short name: the barriers, the controller and the solver (no set-up)."""
        ctrl = self.controller.name if self.controller is not None else None
        return f"SafetyFilter({self.cbfs}, controller={ctrl}, solver={self.solver}"

    def __repr__(self) -> str:
        fast = "" if self.fast == "auto" else f", fast={self.fast}"
        runs = self._step.describe() if self._step is not None else (
            "autodiff" if self.fast is False else "fast path not set up yet")
        return f"{self.label()}{fast}; {runs})"
