"""`FastFilter`: a `SafetyFilter` whose step runs as generated straight-line code.

The filter step (nominal controller, each barrier's autodiff jet and HOCBF chain, the learned
remainders added, the closed-form QP) is traced once at one state and emitted as a C loop over
states (or as Python float code for one state when no C compiler is found). Results equal the
autodiff filter's to rounding; anything the fast path cannot trace falls back to it, with a
`FastPathWarning` that says why.
"""
from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import torch
from torch import Tensor

from ..errors import ConfigError
from ..qp import QPProblem
from ..safety_filter import FilterResult
from ..system import System
from . import qp as fused_qp
from .cbuild import BuildError, compiler
from .codegen import CFunction, StepSpec, c_kernel, py_kernel
from .result import FusedResult, raise_if_infeasible
from .step import step_function
from .scalar import TraceError
from .trace import Traced, trace

if TYPE_CHECKING:
    from ..residual import ResidualModel
    from ..safety_filter import SafetyFilter

#: QP backends whose answer is exact (the fused closed form then equals them to rounding)
EXACT_SOLVERS = ("closed-form", "active-set")
#: how close the fast path must come to the autodiff filter on the sample states at set-up
VALIDATION_TOL = 1e-9

QPMode = Literal["auto", "fused", "solver"]
Backend = Literal["auto", "c", "python"]


class FastPathWarning(UserWarning):
    """The fast path could not be used for a filter (or a rollout) and the autodiff one runs instead."""


#: the most states the Python backend filters one by one (more go to the autodiff filter)
PYTHON_MAX_BATCH = 64


@dataclass
class _Compiled:
    """The kernels of one state of the filter's components (see `FastFilter._stamp`)."""

    stamp: tuple
    spec: StepSpec
    step: Traced
    c: CFunction | None
    py: Callable[..., tuple[list[float], ...]] | None
    setup_s: float

    def __post_init__(self) -> None:
        layout = self.spec.layout(False)
        self.width = layout.width
        self.offsets = {name: layout.offset(name) for name in layout.sizes}
        self.residual = "r" in self.spec.inputs
        self.torch_controller = "k" in self.spec.inputs


class FastFilter:
    """The fast path of a `SafetyFilter`: same methods, results equal to rounding.

    Args:
        source: the filter; its components are read on every call, and a change of any of them
            (or of a system parameter) retraces; mutate other attributes in place and call `retrace`.
        qp: ``"auto"`` fuses the exact closed-form QP where one exists (one constraint, or one
            control) and otherwise calls the filter's backend; ``"fused"`` requires the closed
            form; ``"solver"`` always calls the backend (exactness is then the backend's).
        backend: ``"c"`` (generated C, any batch), ``"python"`` (float code, one state at a time)
            or ``"auto"`` (C when a compiler is found).
        validate: compare with the autodiff filter on seeded sample states at set-up.
    """

    def __init__(self, source: SafetyFilter, qp: QPMode = "auto", backend: Backend = "auto",
                 validate: bool = True) -> None:
        if qp not in ("auto", "fused", "solver"):
            raise ConfigError(f"FastFilter qp must be 'auto', 'fused' or 'solver', got {qp!r}")
        if backend not in ("auto", "c", "python"):
            raise ConfigError(f"FastFilter backend must be 'auto', 'c' or 'python', got {backend!r}")
        if backend == "c" and compiler() is None:
            raise ConfigError("FastFilter backend='c' needs a C compiler (set HOCBF_CC or CC, or install gcc)")
        self.source, self.qp_mode, self.validate = source, qp, validate
        self.backend: Backend = "c" if backend == "auto" and compiler() is not None else (
            "python" if backend == "auto" else backend)
        self._compiled: _Compiled | None = None
        self._failed: tuple | None = None
        self._rollouts: dict[tuple, Any] = {}
        self._ensure()

    # the filter's components, read through ---------------------------------------------------
    @property
    def system(self) -> System:
        return self.source.system

    @property
    def cbfs(self):
        return self.source.cbfs

    @property
    def controller(self):
        return self.source.controller

    @property
    def solver(self):
        return self.source.solver

    @property
    def residuals(self):
        return self.source.residuals

    @property
    def setup_seconds(self) -> float:
        """Seconds the last trace, code generation and compilation took (0 when it fell back)."""
        return self._compiled.setup_s if self._compiled is not None else 0.0

    @property
    def active(self) -> bool:
        """Whether the generated code runs (else every call goes to the autodiff filter)."""
        return self._ensure() is not None

    def retrace(self) -> None:
        """Forget the generated code; the next call traces again (after an in-place change)."""
        self._compiled, self._failed = None, None
        self._rollouts.clear()

    def _stamp(self) -> tuple:
        """What the trace depends on, cheaply: the components' identities, the parameters, the box."""
        src, system = self.source, self.source.system
        return (id(system), type(system), tuple(system._params.items()), system.control_bounds, tuple(map(id, src.cbfs)),
                tuple(tuple(c.c) for c in src.cbfs), id(src.controller), tuple(map(id, src.residuals)),
                id(src.solver), getattr(src.solver, "policy", None), getattr(src.solver, "slack_weight", None))

    # set-up ------------------------------------------------------------------------------------
    def _ensure(self) -> _Compiled | None:
        stamp = self._stamp()
        if self._compiled is not None and self._compiled.stamp == stamp:
            return self._compiled
        if self._failed == stamp:
            return None
        self._compiled, self._rollouts = None, {}
        start = time.perf_counter()
        try:
            compiled = self._compile(stamp)
        except (TraceError, BuildError) as exc:
            self._failed = stamp
            warnings.warn(f"hocbf fast path off for {self.source!r}: {exc}; the autodiff filter runs instead",
                          FastPathWarning, stacklevel=3)
            return None
        compiled.setup_s = time.perf_counter() - start
        self._compiled = compiled
        if self.validate:
            problem = self._validate()
            if problem:
                self._compiled, self._failed = None, stamp
                warnings.warn(f"hocbf fast path off for {self.source!r}: {problem}; the autodiff filter runs "
                              "instead", FastPathWarning, stacklevel=3)
                return None
        return self._compiled

    def _spec(self) -> StepSpec:
        src = self.source
        n, m, q = src.system.state_dim, src.system.control_dim, len(src.cbfs)
        inputs = {"x": n, "t": 0}
        nr = sum(c.relative_degree + m + 1 for c, r in zip(src.cbfs, src.residuals) if r is not None)
        if nr:
            inputs["r"] = nr
        solver = src.solver
        if solver.max_constraints is not None and q > solver.max_constraints and self.qp_mode != "fused":
            mode = None  # the backend's own ConfigError is raised at call time, as the autodiff filter's
        elif self.qp_mode == "solver":
            mode = None
        elif fused_qp.fusable(m, q):
            mode = "scalar" if m == 1 else "row"  # the interval is cheaper than the breakpoint search
        elif self.qp_mode == "fused":
            raise ConfigError(f"FastFilter qp='fused' has no closed form for m={m} controls and q={q} "
                              "constraints; use qp='auto' (the filter's backend solves the QP)")
        else:
            mode = None
        box = src.system.control_bounds
        return StepSpec(n, m, q, inputs, box[0] if box else None, box[1] if box else None, mode,
                        float(getattr(solver, "slack_weight", 1e6)))

    def _compile(self, stamp: tuple) -> _Compiled:
        spec = self._spec()
        outputs = ["u_nom", "A", "b", "h"]
        m = spec.m
        try:
            step = trace(step_function(self.source, traced_controller=True), spec.inputs, outputs)
        except TraceError:
            # a controller that cannot be traced (random exploration noise, a network) runs in
            # torch and its u enters the generated code as an input; the rest is still traced
            spec.inputs["k"] = m
            step = trace(step_function(self.source, traced_controller=False), spec.inputs, outputs)
        if step.shapes["u_nom"] != (m,):
            from ..errors import ShapeError

            raise ShapeError(f"controller {self.source.controller.name} returned {(1, *step.shapes['u_nom'])}, "
                             f"expected {(1, m)}")
        c_fn = c_kernel(spec, step) if self.backend == "c" else None
        py_fn = py_kernel(spec, step) if self.backend == "python" else None
        return _Compiled(stamp, spec, step, c_fn, py_fn, 0.0)

    def _validate(self) -> str | None:
        """Why the generated code disagrees with the autodiff filter on sample states (``None``: it agrees).

        The user's controller is called once (and not at all when it runs in torch: it may draw
        random numbers, whose generator must not advance), so validation has no side effects.
        """
        from ..chain import sample_states

        compiled = self._compiled
        src, spec = self.source, compiled.spec
        x, t = sample_states(src.system, n=16, seed=7)
        try:
            with torch.no_grad():
                A, b, h = src._constraints_autodiff(x, t)
        except Exception:  # noqa: BLE001 - states where the model itself fails say nothing of the trace
            return None
        extra = [self._remainders(x, t)] if compiled.residual else []
        if compiled.torch_controller:
            k = torch.zeros(len(x), spec.m, dtype=torch.float64)
            extra.append(k)
        got = self._execute(compiled, x, t, extra)
        if got is None:
            return None
        off, q, m = compiled.offsets, spec.q, spec.m
        if not compiled.torch_controller:
            with torch.no_grad():
                k = src.controller(x, t)
        box = src.system.bounds(x)
        lb, ub = (None, None) if box is None else (box[0].expand(len(x), m), box[1].expand(len(x), m))
        checks = [("u_nominal", got[:, off["u_nom"]:off["u_nom"] + m], k), ("a", got[:, off["A"]:off["A"] + q * m],
                  A.reshape(len(x), -1)), ("b", got[:, off["b"]:off["b"] + q], b), ("h", got[:, off["h"]:off["h"] + q], h)]
        if spec.qp is not None:
            exact = getattr(src.solver, "name", "") in EXACT_SOLVERS
            with torch.no_grad():
                u = src.solver.solve(QPProblem(k.to(torch.float64), A, b, lb, ub)).u
            checks.append(("u", got[:, off["u"]:off["u"] + m], u, VALIDATION_TOL if exact else 1e-5))
        for name, g, w, *tol in checks:
            err = float(((g - w).abs() / (1 + w.abs())).max())
            if not err <= (tol[0] if tol else VALIDATION_TOL):
                return f"its {name} differs from the autodiff filter's by {err:.3g} on sample states"
        return None

    def _execute(self, compiled: _Compiled, x: Tensor, t: Tensor, extra: list[Tensor]) -> Tensor | None:
        """The kernel's output rows ``(B, width)`` for inputs ``x, t, *extra`` (``None``: a non-finite row)."""
        if compiled.c is not None:
            x, t = x.contiguous(), t.contiguous()
            out = torch.empty(x.shape[0], compiled.width, dtype=torch.float64)
            code = compiled.c(x.shape[0], x.data_ptr(), t.data_ptr(), *[e.data_ptr() for e in extra], out.data_ptr())
            return None if code >= 0 else out
        return self._run_python(compiled, x, t, extra)

    # the filter --------------------------------------------------------------------------------
    def filter(self, x: Tensor, t: Tensor) -> FilterResult:
        """Filter a batch ``x: (B, n)``, ``t: (B,)``, as `SafetyFilter.filter`."""
        result = self._run(x, t)
        return result if result is not None else self.source._filter_autodiff(x, t)

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        """The filtered input ``(B, m)``."""
        result = self._run(x, t)
        return result.u if result is not None else self.source._filter_autodiff(x, t).u

    def constraints(self, x: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Stacked rows ``A: (B, q, m)``, ``b: (B, q)`` and barrier values ``h: (B, q)``."""
        result = self._run(x, t, solve=False)
        if result is None:
            return self.source._constraints_autodiff(x, t)
        return result.a, result.b, result.h

    def check_start(self, x0: Tensor, t0: Tensor) -> None:
        """As `SafetyFilter.check_start` (autodiff: once per rollout)."""
        self.source.check_start(x0, t0)

    def with_residuals(self, residuals: Sequence[ResidualModel | None] | None) -> FastFilter:
        """The same fast filter with other residuals."""
        return FastFilter(self.source.with_residuals(residuals), self.qp_mode, self.backend, self.validate)

    def _eligible(self, x: Tensor, t: Tensor) -> bool:
        return (x.dtype is torch.float64 and x.is_cpu and x.dim() == 2 and t.dim() == 1
                and x.shape[1] == self.source.system.state_dim and t.shape[0] == x.shape[0]
                and not x.requires_grad)

    def _remainders(self, x: Tensor, t: Tensor) -> Tensor | None:
        """The residuals' outputs packed per state as ``[Δ (r), Σ (m), margin]`` per barrier: ``(B, nr)``."""
        parts = []
        B, m = x.shape[0], self.source.system.control_dim
        with torch.no_grad():
            for cbf, res in zip(self.source.cbfs, self.source.residuals):
                if res is None:
                    continue
                rem = res(x, t)
                r = cbf.relative_degree
                parts.append(rem.delta.to(x) if rem.delta is not None else x.new_zeros(B, r))
                parts.append(rem.sigma.to(x) if rem.sigma is not None else x.new_zeros(B, m))
                parts.append(rem.margin.to(x).reshape(B, 1) if rem.margin is not None else x.new_zeros(B, 1))
        return torch.cat(parts, 1).contiguous() if parts else None

    def _run(self, x: Tensor, t: Tensor, solve: bool = True) -> FilterResult | None:
        """The generated code's result, or ``None`` where the autodiff filter must run instead."""
        compiled = self._ensure()
        if compiled is None or not self._eligible(x, t):
            return None
        spec, B = compiled.spec, x.shape[0]
        if t.dtype is not torch.float64:
            t = t.to(torch.float64)
        extra = self._extra_inputs(compiled, x, t)
        if compiled.c is not None:
            x, t = x.contiguous(), t.contiguous()
            out = torch.empty(B, compiled.width, dtype=torch.float64)
            if extra:
                code = compiled.c(B, x.data_ptr(), t.data_ptr(), *[e.data_ptr() for e in extra], out.data_ptr())
            else:
                code = compiled.c(B, x.data_ptr(), t.data_ptr(), out.data_ptr())
            if code >= 0:
                return None  # a non-finite constraint: the autodiff filter names the state
            infeasible = -1 - code
        elif B <= PYTHON_MAX_BATCH:
            out = self._run_python(compiled, x, t, extra)
            if out is None:
                return None
            infeasible = int((out[:, compiled.offsets["status"]] != 0).sum()) if spec.qp is not None else 0
        else:
            return None
        if spec.qp is None:
            return self._solve(compiled, out, x, solve)
        if infeasible and getattr(self.source.solver, "policy", "slack") == "raise":
            raise_if_infeasible(out[:, compiled.offsets["status"]].to(torch.int64), B)
        return FusedResult(out, compiled.offsets, spec.q, spec.m)

    def _solve(self, compiled: _Compiled, out: Tensor, x: Tensor, solve: bool) -> FilterResult:
        """The filter's own backend on the generated constraints."""
        spec, B, off = compiled.spec, x.shape[0], compiled.offsets
        m, q = spec.m, spec.q
        u_nom, A = out[:, off["u_nom"]:off["u_nom"] + m], out[:, off["A"]:off["A"] + q * m].reshape(B, q, m)
        b, h = out[:, off["b"]:off["b"] + q], out[:, off["h"]:off["h"] + q]
        if not solve:
            return FilterResult(u_nom, u_nom, torch.zeros(B, dtype=torch.int64), A, b, h)
        box = self.source.system.bounds(x)
        lb, ub = (None, None) if box is None else (box[0].expand(B, m), box[1].expand(B, m))
        result = self.source.solver(QPProblem(u_nom, A, b, lb, ub))
        return FilterResult(result.u, u_nom, result.status, A, b, h, result.slack)

    def _extra_inputs(self, compiled: _Compiled, x: Tensor, t: Tensor) -> list[Tensor]:
        """The inputs after ``x, t``: the packed remainders ``r`` and the torch controller's ``k``."""
        extra = []
        if compiled.residual:
            extra.append(self._remainders(x, t))
        if compiled.torch_controller:
            with torch.no_grad():
                k = self.source.controller(x, t)
            m = compiled.spec.m
            if tuple(k.shape) != (x.shape[0], m):
                from ..errors import ShapeError

                raise ShapeError(f"controller {self.source.controller.name} returned {tuple(k.shape)}, "
                                 f"expected {(x.shape[0], m)}")
            extra.append(k.to(torch.float64).contiguous())
        return extra

    def _run_python(self, compiled: _Compiled, x: Tensor, t: Tensor, extra: list[Tensor]) -> Tensor | None:
        """One state at a time in Python floats; ``None`` on a non-finite constraint."""
        rows = []
        xs, ts = x.tolist(), t.tolist()
        es = [e.tolist() for e in extra]
        lo, hi = compiled.offsets["A"], compiled.offsets["h"]
        try:
            for i in range(len(xs)):
                args = [*xs[i], ts[i], *(v for e in es for v in e[i])]
                flat = [v for f in compiled.py(*args) for v in f]  # type: ignore[misc]
                if not all(math.isfinite(v) for v in flat[lo:hi]):
                    return None
                rows.append(flat)
        except (ValueError, ZeroDivisionError, OverflowError):  # math's domain errors: autodiff gives inf/nan
            return None
        return torch.tensor(rows, dtype=torch.float64)

    # rollouts ----------------------------------------------------------------------------------
    def fused_step(self, system: System, dt: float) -> Callable[[Tensor, Tensor], tuple[Tensor, ...]] | None:
        """``(x, t) → (u, status, x_next, h)``: the filter then one RK4 step of ``system``, fused
        (``None`` where the fast path cannot; `simulate` then runs the filter and RK4 apart)."""
        from .rollout import fused_step

        return fused_step(self, system, dt)

    def __repr__(self) -> str:
        state = f"{self.backend} backend" if self.active else "autodiff fallback"
        return f"FastFilter({self.source!r}, {state})"


def compile_filter(filt: SafetyFilter, qp: QPMode = "auto", backend: Backend = "auto",
                   validate: bool = True) -> FastFilter:
    """The fast path of ``filt`` (traced, generated and compiled now; see `FastFilter`)."""
    return FastFilter(filt, qp=qp, backend=backend, validate=validate)
