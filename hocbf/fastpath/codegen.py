"""Generated kernels of one filter step: the traced programs as a C loop over states, or Python.

A filter step of one state is the traced program (controller, every barrier's jet and chain,
the remainders added) followed by the closed-form QP of `.qp` or, for several rows and inputs in C,
the exact dense QP of `.dense_qp` (``hocbf_dense_qp``); a rollout step also runs the
traced RK4 step of the real system on the filtered ``u``. Per state the C kernel writes one row
``[u_nom (m), A (q·m), b (q), h (q) | u (m), status, slack (p) | x_next (n)]``.
"""
from __future__ import annotations

import ctypes
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from . import dense_qp, qp
from .cbuild import build
from .scalar import C_PRELUDE, PY_NAMESPACE, Scalar, emit_body
from .trace import Traced


@dataclass
class Layout:
    """Column offsets of the fields of one state's output row."""

    sizes: dict[str, int] = field(default_factory=dict)

    def add(self, name: str, size: int) -> None:
        self.sizes[name] = size

    @property
    def width(self) -> int:
        return sum(self.sizes.values())

    def offset(self, name: str) -> int:
        off = 0
        for key, size in self.sizes.items():
            if key == name:
                return off
            off += size
        raise KeyError(name)


@dataclass
class StepSpec:
    """What one kernel computes: sizes, the box, the QP (``None``: constraints only), the inputs."""

    n: int
    m: int
    q: int
    inputs: dict[str, int]
    lb: Sequence[float] | None
    ub: Sequence[float] | None
    qp: str | None  # "row" (q == 1), "scalar" (m == 1), "dense" (C only: q <= 16, m <= 8) or None
    rho: float

    @property
    def slack_dim(self) -> int:
        return 1 if self.qp == "row" else self.q

    def layout(self, rollout: bool) -> Layout:
        lay = Layout()
        for name, size in (("u_nom", self.m), ("A", self.q * self.m), ("b", self.q), ("h", self.q)):
            lay.add(name, size)
        if self.qp is not None:
            lay.add("u", self.m)
            lay.add("status", 1)
            lay.add("slack", self.slack_dim)
        if rollout:
            lay.add("x_next", self.n)
        return lay


def _box(spec: StepSpec) -> tuple[list[float], list[float]]:
    lb = [-math.inf] * spec.m if spec.lb is None else [float(v) for v in spec.lb]
    ub = [math.inf] * spec.m if spec.ub is None else [float(v) for v in spec.ub]
    return lb, ub


def _c_float(v: float) -> str:
    if math.isinf(v):
        return "INFINITY" if v > 0 else "(-INFINITY)"
    return repr(float(v))


def c_source(spec: StepSpec, step: Traced, rk4: Traced | None = None) -> str:
    """The C source of ``int64_t hocbf_step(B, inputs..., out)``: it returns the first state whose
    constraint is not finite (or whose dense QP hit its iteration limit), else ``-1 −`` the number
    of infeasible QPs."""
    lay = spec.layout(rk4 is not None)
    names = list(spec.inputs)

    def load(name: str, j: int) -> str:
        w = spec.inputs[name]
        return f"{name}[i * {w} + {j}]" if w else f"{name}[i]"

    outs = [o for key in ("u_nom", "A", "b", "h") for o in step.outputs[key]]
    lines, exprs = emit_body(step.program, outs, "c", load, "v")
    body = [*lines, f"double* o = out + i * {lay.width};"]
    body += [f"o[{k}] = {e};" for k, e in enumerate(exprs)]
    q, m = spec.q, spec.m
    a0, b0, u0 = lay.offset("A"), lay.offset("b"), lay.offset("u_nom")
    finite = " && ".join(f"isfinite(o[{k}])" for k in range(a0, b0 + q))
    body.append(f"if (bad < 0 && !({finite})) bad = i;")
    if spec.qp == "row":
        body.append(f"hocbf_qp_row({m}, o + {u0}, o + {a0}, o[{b0}], LB, UB, {spec.rho!r}, "
                    f"o + {lay.offset('u')}, o + {lay.offset('slack')}, o + {lay.offset('status')});")
    elif spec.qp == "scalar":
        body.append(f"hocbf_qp_scalar({q}, o[{u0}], o + {a0}, o + {b0}, LB[0], UB[0], {spec.rho!r}, "
                    f"o + {lay.offset('u')}, o + {lay.offset('slack')}, o + {lay.offset('status')});")
    elif spec.qp == "dense":
        # rho > 0: the slack policy, else least-violation (``raise`` is checked on the statuses after)
        policy = dense_qp.SLACK if spec.rho > 0 else dense_qp.LEAST_VIOLATION
        body.append(f"{{ int s = hocbf_dense_qp({m}, {q}, o + {u0}, o + {a0}, o + {b0}, LB, UB, {policy}, "
                    f"{spec.rho!r}, o + {lay.offset('u')}, o + {lay.offset('slack')}); "
                    f"o[{lay.offset('status')}] = s; if (s == {dense_qp.FAILED} && bad < 0) bad = i; }}")
    if spec.qp is not None:
        body.append(f"infeasible += o[{lay.offset('status')}] != 0.0;")
    if rk4 is not None:
        u_off = lay.offset("u")

        def load_rk4(name: str, j: int) -> str:
            return f"o[{u_off + j}]" if name == "u" else load(name, j)

        rk_lines, rk_exprs = emit_body(rk4.program, rk4.outputs["x_next"], "c", load_rk4, "w")
        body += ["{", *rk_lines, *(f"o[{lay.offset('x_next') + k}] = {e};" for k, e in enumerate(rk_exprs)), "}"]
    lb, ub = _box(spec)
    params = ", ".join(f"const double* restrict {name}" for name in names)
    return "\n".join([
        C_PRELUDE, qp.C_SOURCE, *([dense_qp.DENSE_QP_C] if spec.qp == "dense" else []),
        f"int64_t hocbf_step(int64_t B, {params}, double* restrict out) {{",
        f"    static const double LB[{m}] = {{{', '.join(map(_c_float, lb))}}};",
        f"    static const double UB[{m}] = {{{', '.join(map(_c_float, ub))}}};",
        "    (void)LB; (void)UB;",
        "    int64_t bad = -1, infeasible = 0;",
        "    for (int64_t i = 0; i < B; ++i) {",
        *("        " + line for line in body),
        "    }",
        "    return bad >= 0 ? bad : -1 - infeasible;",
        "}",
    ])


CFunction = Callable[..., int]


def c_kernel(spec: StepSpec, step: Traced, rk4: Traced | None = None) -> CFunction:
    """The compiled ``hocbf_step`` (``(B, *input pointers, out pointer) → code``, see `c_source`)."""
    lib = build(c_source(spec, step, rk4))
    fn = lib.hocbf_step
    fn.argtypes = [ctypes.c_int64] + [ctypes.c_void_p] * (len(spec.inputs) + 1)
    fn.restype = ctypes.c_int64
    fn._hocbf_lib = lib  # keep the library alive with the function
    return fn


PyKernel = Callable[..., tuple[float, ...]]


def py_kernel(spec: StepSpec, step: Traced) -> Callable[..., tuple[list[float], ...]]:
    """One state in Python floats: ``(*inputs) → (u_nom, A, b, h[, u, status, slack])`` (flat lists)."""
    if spec.qp == "dense":
        raise ValueError("the dense QP is fused in C only; the Python kernel hands it to the backend (qp=None)")
    args = [f"{name}{j}" for name, w in spec.inputs.items() for j in range(max(w, 1))]
    outs = [o for key in ("u_nom", "A", "b", "h") for o in step.outputs[key]]
    lines, exprs = emit_body(step.program, outs, "py", lambda name, j: f"{name}{j}", "v")
    source = "\n    ".join([f"def kernel({', '.join(args)}):", *lines, f"return ({', '.join(exprs)},)"])
    namespace = dict(PY_NAMESPACE)
    exec(compile(source, "<hocbf fast path>", "exec"), namespace)
    kernel: PyKernel = namespace["kernel"]  # type: ignore[assignment]
    m, q = spec.m, spec.q
    lb, ub = _box(spec)
    cuts = [0, m, m + q * m, m + q * m + q, m + q * m + 2 * q]

    def run(*inputs: float) -> tuple[list[float], ...]:
        flat = kernel(*inputs)
        u_nom, A, b, h = (list(flat[cuts[i]:cuts[i + 1]]) for i in range(4))
        if spec.qp == "row":
            u, status, slack = qp.solve_row(u_nom, A, b[0], lb, ub, spec.rho)
        elif spec.qp == "scalar":
            u, status, slack = qp.solve_scalar(u_nom[0], A, b, lb[0], ub[0], spec.rho)
        else:
            return u_nom, A, b, h
        return u_nom, A, b, h, u, [status], slack

    run.source = source  # type: ignore[attr-defined]
    return run


def outputs_of(traced: Traced, names: Sequence[str]) -> list[Scalar]:
    """The flat output scalars of ``names``."""
    return [o for key in names for o in traced.outputs[key]]
