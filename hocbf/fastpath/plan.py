"""What to generate for one filter: the kernel's spec (sizes, inputs, which QP is fused) and its kernels.

This is the one place that decides which QP runs inside the generated code (`fused_qp`); the
filter's own backend (``hocbf.solver_choice``) solves whatever is not fused.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from torch import Tensor

from ..chain import sample_states
from ..errors import ConfigError, ShapeError
from ..params import RunTimeParams
from . import dense_qp, network
from .buffer import OutputBuffer
from . import closed_form as fused
from .codegen import CFunction, StepSpec, c_kernel, py_kernel
from .program import TraceError
from .step import exact_arity, step_function
from .trace import Traced, trace

if TYPE_CHECKING:
    from ..safety_filter import SafetyFilter

#: QP backends whose answer is exact (the fused closed form then equals them to rounding)
EXACT_SOLVERS = ("closed-form", "active-set")

QPMode = Literal["auto", "fused", "solver"]
Backend = Literal["auto", "c", "python"]


@dataclass
class Kernel:
    """The kernels of one state of the filter's components (``stamp``: what they were traced from)."""

    stamp: tuple
    spec: StepSpec
    step: Traced
    c: CFunction | None
    py: Callable[..., tuple[list[float], ...]] | None
    setup_s: float
    #: the run-time parameters (read from the input ``p`` when it is one, else ``baked`` in as constants)
    params: RunTimeParams | None = None
    baked: tuple[float, ...] | None = None
    #: where a learned residual's network runs, and why
    networks: str = "no learned residual"
    #: the fused networks' layers (`network.packed_weights`), the kernel's input ``w``
    weights: Tensor | None = None
    #: the components as they were traced (`FastFilter._snapshot`), compared on every call
    seen: tuple = ()
    #: the rows' VJP (`backward.build_vjp`), built on the first call that asks for a gradient
    vjp: object = None

    def __post_init__(self) -> None:
        layout = self.spec.layout(False)
        self.width = layout.width
        self.offsets = {name: layout.offset(name) for name in layout.sizes}
        self.arguments = self.spec.arguments
        self.params_only = self.arguments == ["x", "t", "p"]
        self.residual = "r" in self.spec.inputs
        self.torch_controller = "k" in self.spec.inputs
        self.out = OutputBuffer()  # the batch path's output rows, reused across calls of one batch size


def dense_fusable(m: int, q: int) -> bool:
    """Whether the exact dense QP (`dense_qp`, C only) takes ``m`` controls and ``q`` rows."""
    return m <= dense_qp.MAXM and q <= dense_qp.MAXQ


def fused_qp(source: SafetyFilter, qp_mode: QPMode, backend: Backend = "c") -> tuple[str | None, str]:
    """The QP the generated code solves (``"row"``, ``"scalar"``, ``"dense"`` or ``None``: the backend) and why."""
    m, q, solver = source.system.control_dim, len(source.row_names), source.solver
    if qp_mode == "solver":
        return None, f"backend {solver.name!r} kept (qp='solver')"
    if fused.fusable(m, q):
        # the interval is cheaper than the breakpoint search
        return ("scalar" if m == 1 else "row"), f"the exact closed form for {'one control' if m == 1 else 'one row'}"
    if dense_fusable(m, q) and backend == "c":
        return "dense", f"the exact dense QP (Goldfarb-Idnani) for {q} rows and {m} controls, in C"
    if dense_fusable(m, q):
        why = f"the dense QP for {q} rows is fused in C only, the Python kernel hands it to backend {solver.name!r}"
    else:
        why = (f"q={q} rows and m={m} controls exceed the fused dense QP's q <= {dense_qp.MAXQ}, "
               f"m <= {dense_qp.MAXM}: backend {solver.name!r} solves it")
    if qp_mode == "fused":
        raise ConfigError(f"FastFilter qp='fused' cannot fuse this QP ({why}); use qp='auto' "
                          "(the filter's backend solves the QP)")
    return None, why


def make_spec(source: SafetyFilter, qp_mode: QPMode, backend: Backend = "c") -> StepSpec:
    """The kernel's sizes, inputs (``x, t`` and the residuals' ``r``), box and fused QP."""
    n, m, q = source.system.state_dim, source.system.control_dim, len(source.row_names)
    inputs = {"x": n, "t": 0}
    nr = sum(c.relative_degree + m + 1 for c, r in zip(source.cbfs, source.residuals) if r is not None)
    if nr:
        inputs["r"] = nr
    box = source.system.control_bounds
    return StepSpec(n, m, q, inputs, box[0] if box else None, box[1] if box else None,
                    fused_qp(source, qp_mode, backend)[0], fused_rho(source.solver))


def build_kernel(source: SafetyFilter, stamp: tuple, qp_mode: QPMode, backend: Backend, given: bool) -> Kernel:
    """Trace, emit and build the step; ``given``: the nominal input ``k`` is an input of the kernel.

    A controller that cannot be traced (random exploration noise, a network) runs in torch and
    its ``u`` enters as the input ``k`` too; the rest is still traced. The run-time parameters
    (`hocbf.params`) enter as the shared input ``p``; where they cannot be traced as inputs (a
    Python branch on one), they are traced as constants and a change of them retraces.
    """
    spec = make_spec(source, qp_mode, backend)
    params = RunTimeParams.of(source)
    step = None
    # run-time parameters as inputs, else as constants; last, f, g and h functionalized (in-place code)
    attempts = ([(True, False)] if params else []) + [(False, False), (False, True)]
    for i, (symbolic, functional) in enumerate(attempts):
        inputs = dict(spec.inputs, **({"p": params.size} if symbolic else {}))
        try:
            step, spec.inputs = _trace_step(source, inputs, params if symbolic else None, given, functional)
            break
        except TraceError as exc:
            if i == len(attempts) - 1:
                raise exc from None
    m = spec.m
    if step.shapes["u_nom"] != (m,):
        raise ShapeError(f"controller {source.controller.name} returned {(1, *step.shapes['u_nom'])}, "
                         f"expected {(1, m)}")
    spec.shared = ("p",) if "p" in spec.inputs else ()
    why = "no learned residual"
    if backend == "c" and "r" in spec.inputs:
        spec.networks, why = fused_networks(source, spec, params if "p" in spec.inputs else None)
    c_fn = c_kernel(spec, step) if backend == "c" else None
    py_fn = py_kernel(spec, step) if backend == "python" else None
    symbolic = "p" in spec.inputs
    weights = network.packed_weights([net.dense for net in spec.networks]) if spec.networks else None
    return Kernel(stamp, spec, step, c_fn, py_fn, 0.0, params if params else None,
                  None if symbolic or not params else baked_values(params), why, weights)


def fused_networks(source: SafetyFilter, spec: StepSpec, params: RunTimeParams | None) -> tuple[tuple, str]:
    """The residuals' networks for the kernel to compute (all or none), and what was decided and why."""
    nets, offset = [], 0
    x, t = sample_states(source.system, n=16, seed=7)
    for cbf, res in zip(source.cbfs, source.residuals):
        if res is None:
            continue
        rd = cbf.relative_degree
        dense = network.dense_network(res, rd, spec.m)
        if isinstance(dense, str):
            return (), f"learned residual in torch ({dense})"
        problem = network.agrees(res, network.DenseResidual(dense, rd, spec.m), x, t)
        if problem:
            return (), f"learned residual in torch ({problem})"
        inputs = {"x": spec.n, "t": 0, **({"p": params.size} if params is not None else {})}

        def features(x: Tensor, t: Tensor, p: Tensor | None = None, _fn=dense.features) -> tuple[Tensor]:
            if p is None:
                return (_fn(x, t),)
            with params.substituted(p[0]):
                return (_fn(x, t),)

        try:
            traced = trace(exact_arity(features, len(inputs)), inputs, ["z"])
        except TraceError as exc:
            return (), f"learned residual in torch (its features do not trace: {exc})"
        nets.append(network.FusedNetwork(dense, traced, offset))
        offset += rd + spec.m + 1
    return tuple(nets), "learned residual's network fused into the kernel (float64)"


def _trace_step(source: SafetyFilter, inputs: dict[str, int], params: RunTimeParams | None,
                given: bool, functional: bool = False) -> tuple[Traced, dict[str, int]]:
    """The traced step and its inputs: the controller traced in, else its ``u`` as the input ``k``."""
    outputs = ["u_nom", "A", "b", "h"]
    if not given:
        try:
            return trace(step_function(source, list(inputs), params, functional), inputs, outputs), inputs
        except TraceError as exc:
            # in-place code (autodiff of it gives as_strided views): the controller in torch would fail the same
            # way, and the functional attempt, which build_kernel makes next, tries both (0.8 s saved per build)
            if not functional and "aten.as_strided" in str(exc):
                raise
    inputs = {**inputs, "k": source.system.control_dim}
    return trace(step_function(source, list(inputs), params, functional), inputs, outputs), inputs


def baked_values(params: RunTimeParams) -> tuple[float, ...]:
    """The run-time parameters' values, for a kernel that has them as constants."""
    return tuple(params.vector().tolist())


def fused_rho(solver) -> float:
    """The fused QP's ``rho``: the ``slack`` policy's weight, else ``0`` (least-violation; ``raise`` checks after)."""
    return float(solver.slack_weight) if getattr(solver, "policy", None) == "slack" else 0.0
