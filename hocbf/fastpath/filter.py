"""`FastFilter`: a `SafetyFilter` whose step runs as generated straight-line code (the runtime pass).

The filter step (nominal controller, each barrier's autodiff jet and HOCBF chain, the learned
remainders added, the closed-form QP) is traced once at one state (`plan.build_kernel`) and run
as a C loop over states (or as Python float code for one state when no C compiler is found).
Results equal the autodiff filter's to rounding (`validate`); anything the fast path cannot
trace falls back to it, with a `FastPathWarning` that says why. `FastFilter` implements the
`hocbf.accelerator.CompiledStep` seam through which `SafetyFilter` calls it.
"""
from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from ..errors import ConfigError, NonFiniteError, ShapeError, UserCodeError
from ..params import RunTimeParams
from ..safety_filter import FilterResult
from ..solver_choice import chosen_by_auto
from ..system import System
from . import threads
from .cbuild import BuildError, compiler
from ..errors import FastPathWarning
from .network import versions
from .plan import EXACT_SOLVERS, Backend, Kernel, QPMode, baked_values, build_kernel, fused_qp
from .result import FusedResult, raise_if_infeasible
from .tick import Tick
from .rollout import FusedStep, fused_step
from .program import TraceError
from .explain import fix_for
from .validate import disagreement
from .step import remainders
from .backward import VJP, build_vjp, differentiable_rows, fused_u, torch_backend

if TYPE_CHECKING:
    from ..residual import ResidualModel
    from ..safety_filter import SafetyFilter


#: the most states the Python backend filters one by one (more go to the autodiff filter)
PYTHON_MAX_BATCH = 64
#: after this many retraces caused only by the controller's own assignments, it runs in torch instead (its ``u``
#: an input of the kernel): a stateful controller (an integrator's state) is not retraced at every call
STATEFUL_AFTER = 3
#: why a trace failed, by what it was traced from (`_verdict_key`): a new filter of the same components does not
#: repeat a failing trace (about 1 s)
_FAILED_TRACES: dict[tuple, str] = {}


def _fingerprint(obj: object, depth: int = 3) -> tuple:
    """``obj``'s type and its attributes' values, recursively (tensors of up to 64 entries by value, larger ones
    and objects ``depth`` levels down by id): equal for equal components, so a verdict is shared only by them."""
    if isinstance(obj, torch.Tensor):
        return (tuple(obj.shape), tuple(obj.flatten().tolist())) if obj.numel() <= 64 else ("id", id(obj))
    if isinstance(obj, (int, float, str, bool, type(None))):
        return (obj,)
    if isinstance(obj, (tuple, list)):
        return (type(obj), tuple(_fingerprint(v, depth) for v in obj))
    if isinstance(obj, dict):
        return (dict, tuple((str(k), _fingerprint(v, depth)) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))))
    if depth <= 0 or not hasattr(obj, "__dict__"):
        return ("id", id(obj))
    return (type(obj), tuple((name, _fingerprint(value, depth - 1)) for name, value in sorted(vars(obj).items())))


def _verdict_key(source: SafetyFilter, given: bool, qp_mode: str, backend: str) -> tuple | None:
    """What a trace's verdict depends on, by value (``None``: no key, never cached)."""
    try:
        system = source.system
        key = (given, qp_mode, backend, _fingerprint(system), tuple(system._params.items()), system.control_bounds,
                tuple((_fingerprint(c.barrier), tuple(c.c), c.relative_degree) for c in source.cbfs),
                _fingerprint(source.controller), tuple(type(r) for r in source.residuals),
                type(source.solver), getattr(source.solver, "policy", None))
        hash(key)
    except (TypeError, ValueError, AttributeError):
        return None
    return key


class FastFilter:
    """The fast path of a `SafetyFilter`: same methods, results equal to rounding.

    Args:
        source: the filter; its components are read on every call, and a change of any of them
            (or of a system parameter) retraces; mutate other attributes in place and call `retrace`.
        qp: ``"auto"`` fuses the exact closed form where one exists (one constraint, or one
            control) and otherwise calls the filter's backend; ``"fused"`` requires the closed
            form; ``"solver"`` always calls the backend (exactness is then the backend's).
        backend: ``"c"`` (generated C, any batch), ``"python"`` (float code, one state at a time)
            or ``"auto"`` (C when a compiler is found).
        validate: compare with the autodiff filter on seeded sample states at set-up.
        lazy: trace on the first call instead of now.
    """

    def __init__(self, source: SafetyFilter, qp: QPMode = "auto", backend: Backend = "auto",
                 validate: bool = True, lazy: bool = False) -> None:
        if qp not in ("auto", "fused", "solver"):
            raise ConfigError(f"FastFilter qp must be 'auto', 'fused' or 'solver', got {qp!r}")
        if backend not in ("auto", "c", "python"):
            raise ConfigError(f"FastFilter backend must be 'auto', 'c' or 'python', got {backend!r}")
        if backend == "c" and compiler() is None:
            raise ConfigError("FastFilter backend='c' needs a C compiler (set HOCBF_CC or CC, or install gcc)")
        self.source, self.qp_mode, self.validate = source, qp, validate
        self.backend: Backend = "c" if backend == "auto" and compiler() is not None else (
            "python" if backend == "auto" else backend)
        self._kernels: dict[bool, Kernel] = {}
        self._failed: dict[bool, tuple[tuple, str]] = {}
        self._warned = False
        self._rollouts: dict[tuple, Any] = {}
        self._ticks: dict[bool, Tick] = {}
        #: retraces caused by the traced controller's assignments alone; at `STATEFUL_AFTER` it runs in torch
        self._controller_edits, self._controller_in_torch = 0, False
        #: how many times the step was traced (a run-time parameter change does not trace)
        self.traces = 0
        if not lazy and source.controller is not None:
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
    def _compiled(self) -> Kernel | None:
        """The kernel with the controller traced in (``None`` before set-up or where it fell back)."""
        return self._kernels.get(False)

    @property
    def setup_seconds(self) -> float:
        """Seconds the last trace, code generation and compilation took (0 when it fell back)."""
        kernel = self._compiled or self._kernels.get(True)
        return kernel.setup_s if kernel is not None else 0.0

    @property
    def active(self) -> bool:
        """Whether the generated code runs (else every call goes to the autodiff filter)."""
        return self._ensure(self.source.controller is None) is not None

    def retrace(self) -> None:
        """Forget the generated code; the next call traces again (after an in-place change)."""
        self._kernels, self._failed, self._ticks = {}, {}, {}
        self._rollouts.clear()

    def _stamp(self) -> tuple:
        """What the trace depends on (hashable): the components' identities, the parameters, the box."""
        src = self.source
        system, cbfs, residuals, solver = src.system, src.cbfs, src.residuals, src.solver
        return (id(system), type(system), tuple(system._params.items()), system.control_bounds,
                tuple(map(id, cbfs)), tuple(tuple(c.c) for c in cbfs), id(src.controller), tuple(map(id, residuals)),
                id(solver), getattr(solver, "policy", None), getattr(solver, "slack_weight", None),
                tuple(versions(res) for res in residuals if res is not None))

    #: positions in `_seen`: the system's parameters, the barriers' entries, the controller's assignments, the
    #: residuals and their versions (``None`` in a kernel's snapshot where it was not traced with them)
    _PARAMS, _CBFS, _CONTROLLER_EDITS, _RESIDUALS, _VERSIONS = 1, 4, 6, 7, 8

    def _seen(self, learned: bool = True, controller: bool = True) -> tuple:
        """The components as they are now, read on every call and compared with `==` to the kernel's copy
        (`_snapshot`): `_stamp`'s contents, and the assignments to their attributes (`hocbf.edits`);
        ``learned``: the residuals' tensor versions too (the kernel was traced with one); ``controller``: the
        controller's assignments too (it was traced in, not run in torch)."""
        src = self.source
        system, ctrl, solver, residuals = src.system, src.controller, src.solver, src.residuals
        return (id(system), system._params, system.control_bounds, system._edits,
                [(c, c.c, c.barrier._edits) for c in src.cbfs], id(ctrl),
                getattr(ctrl, "_edits", 0) if controller else None,
                residuals, [versions(r) for r in residuals if r is not None] if learned else None,
                solver, getattr(solver, "policy", None), getattr(solver, "slack_weight", None))

    def _snapshot(self, kernel: Kernel) -> tuple:
        """`_seen` for ``kernel``, its mutable parts copied (lists a user may change in place: the constants)."""
        learned = any(r is not None for r in self.source.residuals)
        seen = list(self._seen(learned, not kernel.torch_controller))
        seen[self._PARAMS], seen[self._RESIDUALS] = dict(seen[self._PARAMS]), list(seen[self._RESIDUALS])
        seen[self._CBFS] = [(c, list(cc), edits) for c, cc, edits in seen[self._CBFS]]
        return tuple(seen)

    def _current(self, kernel: Kernel) -> bool:
        """Whether ``kernel`` was traced from the components as they are now (the check on every call)."""
        traced = kernel.seen
        seen = self._seen(traced[self._VERSIONS] is not None, traced[self._CONTROLLER_EDITS] is not None)
        if traced == seen:
            return kernel.baked is None or kernel.baked == baked_values(kernel.params)
        k = self._CONTROLLER_EDITS
        if traced[:k] + traced[k + 1:] == seen[:k] + seen[k + 1:]:  # only the traced controller's attributes
            self._controller_edits += 1
            if self._controller_edits >= STATEFUL_AFTER and not self._controller_in_torch:
                self._controller_in_torch = True
                warnings.warn(f"hocbf: controller {self.source.controller.name} assigns its attributes between "  # type: ignore[union-attr]
                              "calls (a stateful controller): it now runs in torch and its u enters the generated "
                              "code as an input, instead of a retrace at each change", FastPathWarning, stacklevel=5)
        return False

    # set-up ------------------------------------------------------------------------------------
    def _ensure(self, given: bool = False) -> Kernel | None:
        """The kernel (``given``: ``k`` as an input) for the components as they are now, or ``None``."""
        kernel = self._kernels.get(given)
        if kernel is not None and self._current(kernel):
            return kernel
        stamp = self._stamp()
        failed = self._failed.get(given)
        if failed is not None and failed[0] == stamp:
            return None
        self._kernels.pop(given, None)
        if not given:
            self._rollouts = {}
        start = time.perf_counter()
        key = _verdict_key(self.source, given, self.qp_mode, self.backend)
        if key is not None and key in _FAILED_TRACES:  # the same components failed to trace before
            return self._fall_back(given, stamp, _FAILED_TRACES[key])
        ctrl = self.source.controller
        edits = getattr(ctrl, "_edits", 0)
        try:
            kernel = build_kernel(self.source, stamp, self.qp_mode, self.backend, given or self._controller_in_torch)
            if not kernel.torch_controller and getattr(ctrl, "_edits", 0) != edits:
                # it assigned its own attributes while traced: a stateful controller, whose traced copy would
                # freeze its state; it runs in torch at each call, as in the autodiff filter
                self._controller_in_torch = True
                kernel = build_kernel(self.source, stamp, self.qp_mode, self.backend, True)
        except (TraceError, BuildError) as exc:
            why = str(exc)
            fix = fix_for(why)
            why = f"{why}; {fix}" if fix else why
            if key is not None and isinstance(exc, TraceError):
                _FAILED_TRACES[key] = why
            return self._fall_back(given, stamp, why)
        kernel.setup_s = time.perf_counter() - start
        self.traces += 1
        if self.validate:
            problem = disagreement(self.source, kernel, self._execute, self._extra_inputs)
            if problem:
                return self._fall_back(given, stamp, problem)
        kernel.seen = self._snapshot(kernel)  # after validation: a barrier that assigns its attributes in h is settled
        self._kernels[given] = kernel
        return kernel

    def _fall_back(self, given: bool, stamp: tuple, why: str) -> None:
        self._failed[given] = (stamp, why)
        if self._warned:  # one warning per filter
            return None
        self._warned = True
        warnings.warn(f"hocbf fast path off for {self.source.label()}): {why}; the autodiff filter runs instead",
                      FastPathWarning, stacklevel=4)
        return None

    def _execute(self, kernel: Kernel, x: Tensor, t: Tensor, extra: list[Tensor]) -> Tensor | None:
        """The kernel's output rows ``(B, width)`` for inputs ``x, t, *extra`` (``None``: a non-finite row)."""
        if kernel.c is not None:
            x, t = x.contiguous(), t.contiguous()
            out = torch.empty(x.shape[0], kernel.width, dtype=torch.float64)
            code = kernel.c(x.shape[0], x.data_ptr(), t.data_ptr(), *[e.data_ptr() for e in extra], out.data_ptr())
            return None if code >= 0 else out
        return self._run_python(kernel, x, t, extra)

    # the filter --------------------------------------------------------------------------------
    def filter(self, x: Tensor, t: Tensor, u_nominal: Tensor | None = None,
               params: Mapping[str, object] | None = None) -> FilterResult:
        """Filter a batch ``x: (B, n)``, ``t: (B,)``, as `SafetyFilter.filter` (``params``: for this call only)."""
        if params is not None:
            with RunTimeParams.of(self.source).applied(params):
                return self.filter(x, t, u_nominal)
        if self.source.wants_grad(x, u_nominal):
            result = self.run_differentiable(x, t, u_nominal)
            if result is None:
                self.source.check_differentiable(x, u_nominal)
        else:
            result = self.run(x, t, u_nominal)
        return result if result is not None else self.source._filter_autodiff(x, t, u_nominal)

    def __call__(self, x: Tensor, t: Tensor, u_nominal: Tensor | None = None,
                 params: Mapping[str, object] | None = None) -> Tensor:
        """The filtered input ``(B, m)``."""
        return self.filter(x, t, u_nominal, params).u

    def tick(self, x: Any, t: float, u_nominal: Any = None, out: Any = None) -> tuple[Any, int] | None:
        """One state ``x: (n,)`` on the kernel's own buffers (`Tick`): ``(u: (m,) numpy, status)``, or ``None``
        where the batch path must run (no C kernel, the QP not fused, a torch residual, a non-finite row)."""
        given = u_nominal is not None or self.source.controller is None
        if given and u_nominal is None:
            return None  # no controller and no u_nominal: the batch path raises the error
        tick = self._ticks.get(given)
        if tick is None or tick.kernel is not self._kernels.get(given) or not self._current(tick.kernel):
            try:
                kernel = self._ensure(given)
            except (ShapeError, NonFiniteError, UserCodeError):
                return None
            if kernel is None or not Tick.takes(kernel):
                return None
            tick = self._ticks[given] = Tick(kernel, self.source.system.state_dim, self.source.system.control_dim)
        ran = tick(x, t, u_nominal, out)
        if ran is not None and ran[1] and getattr(self.source.solver, "policy", "slack") == "raise":
            raise_if_infeasible(torch.tensor([ran[1]]), 1)
        return ran

    def constraints(self, x: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Stacked rows ``A: (B, q, m)``, ``b: (B, q)`` and barrier values ``h: (B, q)``."""
        result = self.run(x, t, None, solve=False)
        if result is None:
            return self.source._constraints_autodiff(x, t)
        return result.a, result.b, result.h

    def check_start(self, x0: Tensor, t0: Tensor) -> None:
        """As `SafetyFilter.check_start` (autodiff: once per rollout)."""
        self.source.check_start(x0, t0)

    def with_residuals(self, residuals: Sequence[ResidualModel | None] | None) -> FastFilter:
        """The same fast filter with other residuals."""
        return FastFilter(self.source.with_residuals(residuals), self.qp_mode, self.backend, self.validate)

    def _eligible(self, x: Tensor, t: Tensor, graph: bool = False) -> bool:
        """Whether the kernel takes ``x, t`` (float64 on the CPU, of the system's shape); ``graph``: a call that
        keeps the graph (`run_differentiable`), else ``x`` must not require grad."""
        return (x.dtype is torch.float64 and x.is_cpu and x.dim() == 2 and t.dim() == 1
                and x.shape[1] == self.source.system.state_dim and t.shape[0] == x.shape[0]
                and (graph or not x.requires_grad))

    def _remainders(self, x: Tensor, t: Tensor) -> Tensor | None:
        """The residuals' outputs packed per state (`remainders`), without a graph."""
        with torch.no_grad():
            return remainders(self.source, x, t)

    def run(self, x: Tensor, t: Tensor, u_nominal: Tensor | None = None, solve: bool = True) -> FilterResult | None:
        """The generated code's result, or ``None`` where the autodiff filter must run instead."""
        given = u_nominal is not None or self.source.controller is None
        if not self._eligible(x, t):
            return None
        if u_nominal is not None:
            u_nominal = self.source.nominal(x, t, u_nominal)  # the shape error names u_nominal
            if u_nominal.dtype is not torch.float64 or not u_nominal.is_cpu or u_nominal.requires_grad:
                return None
        elif given:
            return None  # no controller and no u_nominal: the autodiff filter raises the error
        try:
            kernel = self._ensure(given)
        except (ShapeError, NonFiniteError, UserCodeError):  # the user's code failed at the trace's one state:
            # the autodiff filter names it at this batch
            return None
        if kernel is None:
            return None
        spec, B = kernel.spec, x.shape[0]
        if t.dtype is not torch.float64:
            t = t.to(torch.float64)
        extra = [kernel.params.vector()] if kernel.params_only else self._extra_inputs(kernel, x, t, u_nominal)
        if kernel.c is not None:
            x, t = x.contiguous(), t.contiguous()
            out = kernel.out.get(B, kernel.width)
            if extra:
                code = kernel.c(B, x.data_ptr(), t.data_ptr(), *[e.data_ptr() for e in extra], out.data_ptr())
            else:
                code = kernel.c(B, x.data_ptr(), t.data_ptr(), out.data_ptr())
            if code >= 0:
                return None  # a non-finite constraint: the autodiff filter names the state
            infeasible = -1 - code
        elif B <= PYTHON_MAX_BATCH:
            out = self._run_python(kernel, x, t, extra)
            if out is None:
                return None
            infeasible = int((out[:, kernel.offsets["status"]] != 0).sum()) if spec.qp is not None else 0
        else:
            return None
        if spec.qp is None:
            return self._solve(kernel, out, x, solve)
        if infeasible and getattr(self.source.solver, "policy", "slack") == "raise":
            raise_if_infeasible(out[:, kernel.offsets["status"]].to(torch.int64), B)
        return FusedResult(out, kernel.offsets, spec.q, spec.m)

    def run_differentiable(self, x: Tensor, t: Tensor, u_nominal: Tensor | None = None) -> FilterResult | None:
        """`run` with the graph kept from ``u`` (and the rows) to ``x``, ``u_nominal`` and the run-time parameters
        (`backward`: the generated VJP and the QP's adjoint), or ``None`` where the autodiff filter must run: no C
        kernel, not float64 on the CPU, a residual's weights or a parameter traced as a constant asked for."""
        if self.backend != "c" or not (isinstance(x, Tensor) and isinstance(t, Tensor)):
            return None
        if not self._eligible(x, t, graph=True):
            return None
        if u_nominal is not None and not (isinstance(u_nominal, Tensor) and u_nominal.dtype is torch.float64
                                          and u_nominal.is_cpu):
            return None
        if self.source.trained_residuals():
            return None
        given = u_nominal is not None or self.source.controller is None
        if given and u_nominal is None:
            return None
        if u_nominal is not None:
            u_nominal = self.source.nominal(x, t, u_nominal)
        try:
            kernel = self._ensure(given)
        except (ShapeError, NonFiniteError, UserCodeError):
            return None
        if kernel is None or kernel.c is None:
            return None
        if kernel.spec.qp is None and not getattr(self.source.solver, "differentiable", True):
            return None  # a numpy backend solves the rows: no gradient (`check_differentiable` names it)
        if kernel.baked is not None and kernel.params.requires_grad():
            return None  # the parameters are constants of this kernel: no gradient from it
        vjp = self._vjp(kernel)
        t = t.to(torch.float64)
        values, graph = {"x": x.detach(), "t": t}, {"x": x}
        if "r" in kernel.spec.inputs:
            graph["r"] = remainders(self.source, x, t)
        if "k" in kernel.spec.inputs:
            graph["k"] = (u_nominal if u_nominal is not None else self.source.nominal(x, t)).to(torch.float64)
        if "p" in kernel.spec.inputs:
            graph["p"] = kernel.params.graph_vector()
        values.update({name: v.detach().contiguous() for name, v in graph.items() if name != "x"})
        arguments = [kernel.weights if name == "w" else values[name] for name in kernel.arguments[2:]]
        made = differentiable_rows(kernel, vjp, values, graph,
                                   lambda: self._execute(kernel, values["x"], t, arguments))
        if made is None:
            return None  # a non-finite row: the autodiff filter names the state
        (u_nom, A, b, h), out = made
        if kernel.spec.qp is None:
            result = self.source.solve(u_nom, A, b, x)
            return FilterResult(result.u, u_nom, result.status, A, b, h, result.violation)
        u, status = fused_u(out, kernel, (u_nom, A, b, h), self.source)
        if bool((status != 0).any()) and getattr(self.source.solver, "policy", "slack") == "raise":
            raise_if_infeasible(status, x.shape[0])
        return FilterResult(u, u_nom, status, A, b, h, out[:, kernel.offsets["slack"]:kernel.width])

    def _vjp(self, kernel: Kernel) -> VJP:
        """``kernel``'s rows' VJP (`backward.build_vjp`), built on the first differentiable call."""
        if kernel.vjp is None:
            kernel.vjp = build_vjp(self.source, kernel)
        return kernel.vjp

    def gradient_path(self) -> str | None:
        """How gradients run where the generated code runs (``None``: it does not)."""
        kernel = self._kernels.get(self.source.controller is None)
        if kernel is None or kernel.c is None or (
                kernel.spec.qp is None and not getattr(self.source.solver, "differentiable", True)):
            return None
        vjp = self._vjp(kernel)
        rows = "generated VJP (C)" if vjp.c is not None else f"VJP in torch ({vjp.why_torch})"
        relaxed = torch_backend(self.source.solver).name
        qp = (f"the fused QP's adjoint on its active set (KKT; relaxed states: backend {relaxed!r}'s relaxed "
              "solve)" if kernel.spec.qp is not None
              else f"autodiff through backend {self.source.solver.name!r}")
        return f"rows: {rows}; QP: {qp}; a residual's weights: autodiff"

    def _solve(self, kernel: Kernel, out: Tensor, x: Tensor, solve: bool) -> FilterResult:
        """The filter's own backend on the generated constraints."""
        spec, B, off = kernel.spec, x.shape[0], kernel.offsets
        m, q = spec.m, spec.q
        u_nom, A = out[:, off["u_nom"]:off["u_nom"] + m], out[:, off["A"]:off["A"] + q * m].reshape(B, q, m)
        b, h = out[:, off["b"]:off["b"] + q], out[:, off["h"]:off["h"] + q]
        if not solve:
            return FilterResult(u_nom, u_nom, torch.zeros(B, dtype=torch.int64), A, b, h)
        result = self.source.solve(u_nom, A, b, x)
        return FilterResult(result.u, u_nom, result.status, A, b, h, result.violation)

    def _extra_inputs(self, kernel: Kernel, x: Tensor, t: Tensor, u_nominal: Tensor | None = None) -> list[Tensor]:
        """The inputs after ``x, t`` in the kernel's order: the packed remainders ``r``, the nominal ``k``
        (given, or torch's) and the run-time parameters ``p: (P,)``."""
        extra = []
        for name in kernel.arguments[2:]:
            if name == "p":
                extra.append(kernel.params.vector())
            elif name == "r":
                extra.append(self._remainders(x, t))
            elif name == "k":
                if u_nominal is None:
                    with torch.no_grad():
                        u_nominal = self.source.nominal(x, t)
                extra.append(u_nominal.to(torch.float64).contiguous())
            elif name == "w":
                extra.append(kernel.weights)
        return extra

    def _run_python(self, kernel: Kernel, x: Tensor, t: Tensor, extra: list[Tensor]) -> Tensor | None:
        """One state at a time in Python floats; ``None`` on a non-finite constraint."""
        rows = []
        xs, ts = x.tolist(), t.tolist()
        es = [e.tolist() for e in extra]
        lo, hi = kernel.offsets["u_nom"], kernel.offsets["h"]  # k, A, b: a NaN k breaks the QP too
        try:
            for i in range(len(xs)):
                args = [*xs[i], ts[i], *(v for e, ten in zip(es, extra) for v in (e[i] if ten.dim() == 2 else e))]
                flat = [v for f in kernel.py(*args) for v in f]  # type: ignore[misc]
                if not all(math.isfinite(v) for v in flat[lo:hi]):
                    return None
                rows.append(flat)
        except (ValueError, ZeroDivisionError, OverflowError):  # math's domain errors: autodiff gives inf/nan
            return None
        return torch.tensor(rows, dtype=torch.float64)

    # what runs ---------------------------------------------------------------------------------
    def describe(self) -> str:
        """Rows generated (which backend) or autodiff, the QP fused or which backend, and why (sets up)."""
        given = self.source.controller is None
        kernel = self._ensure(given)
        src = self.source
        if kernel is None:
            failed = self._failed.get(given)
            why = failed[1] if failed else "not set up"
            return (f"rows: autodiff (torch.func), fast path off: {why}; QP: backend {src.solver.name!r} "
                    f"{_how_it_runs(src.solver)} ({src.solver_reason})")
        rows = f"rows: generated {f'C ({threads.describe()})' if kernel.c is not None else 'Python (one state at a time)'}"
        nominal = "nominal input k given or run in torch" if kernel.torch_controller else "controller traced"
        if kernel.residual:
            nominal += f", {kernel.networks}"
        if kernel.params is not None:
            nominal += (", run-time parameters " + ", ".join(kernel.params.keys()) +
                        (" read at each call" if kernel.baked is None else " as constants (retraced on change)"))
        if kernel.spec.qp is not None:
            qp = (f"QP: fused in generated code ({fused_qp(src, self.qp_mode, self.backend)[1]}; backend "
                  f"{src.solver.name!r} where autodiff runs: {src.solver_reason})")
        else:
            qp = (f"QP: backend {src.solver.name!r} {_how_it_runs(src.solver)}, on the generated rows "
                  f"({fused_qp(src, self.qp_mode, self.backend)[1]}; {src.solver_reason})")
        return f"{rows}, {nominal}, validated against autodiff to 1e-9; {qp}"

    # rollouts ----------------------------------------------------------------------------------
    def fused_step(self, system: System, dt: float) -> FusedStep | None:
        """The filter then one RK4 step of ``system``, fused (`rollout.FusedStep`; ``None`` where the
        fast path cannot: `simulate` then runs the filter and RK4 apart)."""
        return fused_step(self, system, dt)

    def __repr__(self) -> str:
        state = f"{self.backend} backend" if self.active else "autodiff fallback"
        return f"FastFilter({self.source!r}, {state})"


def _how_it_runs(solver) -> str:
    """What runs a backend's batch: a per-state Python loop (the numpy backends) or batched torch ops."""
    if any(c.__name__ == "NumpyQP" for c in type(solver).__mro__):
        return "called once per state from a Python loop (numpy rows, one solve each)"
    return "batched in torch"


def compile_filter(filt: SafetyFilter, qp: QPMode = "auto", backend: Backend = "auto",
                   validate: bool = True) -> FastFilter:
    """The fast path of ``filt`` (traced, generated and compiled now; see `FastFilter`)."""
    return FastFilter(filt, qp=qp, backend=backend, validate=validate)


def accelerate(source: SafetyFilter, strict: bool) -> FastFilter:
    """The ``"fast"`` accelerator of `hocbf.accelerator`: ``source``'s fast path, traced on its first call.

    ``fast="auto"`` (``strict`` false) fuses the QP only where the filter's backend is exact
    (`plan.EXACT_SOLVERS`), so the generated code equals autodiff to 1e-9, or where
    ``solver="auto"`` picked the backend (daqp for too many active sets to enumerate: the fused
    QP is then the exact one); ``fast=True`` fuses wherever a fused QP exists, as before.
    """
    exact = getattr(source.solver, "name", "") in EXACT_SOLVERS
    auto = chosen_by_auto(getattr(source, "solver_reason", ""))
    return FastFilter(source, qp="auto" if strict or exact or auto else "solver", lazy=True)
