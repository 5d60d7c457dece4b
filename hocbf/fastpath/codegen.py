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

from . import closed_form, dense_qp, network, threads
from .cbuild import build
from .program import C_PRELUDE, PY_NAMESPACE, emit_body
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
    qp: str | None  # "row" (q == 1), "scalar" (m == 1), "dense" (C only: q <= 40, m <= 12) or None
    rho: float
    #: inputs read whole by every state (the run-time parameters ``p``), not one row per state
    shared: tuple[str, ...] = ()
    #: the residuals' networks computed in the kernel (`network.FusedNetwork`): ``r`` is then no input
    networks: tuple = ()

    @property
    def arguments(self) -> list[str]:
        """The kernel's input arrays, in order (``r`` is computed where networks are fused)."""
        names = [name for name in self.inputs if not (name == "r" and self.networks)]
        return names + (["w"] if self.networks else [])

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

    def load(name: str, j: int) -> str:
        w = spec.inputs[name]
        if name in spec.shared:
            return f"{name}[{j}]"
        return f"{name}[i * {w} + {j}]" if w else f"{name}[i]"

    columns = {}
    for j, net in enumerate(spec.networks):
        ensemble = isinstance(net.dense, network.DenseEnsemble)
        out, width = (f"R{j}", len(net.dense.columns)) if ensemble else (f"O{j}", c_network_width(net))
        for c, (kind, v) in enumerate(net.dense.columns):
            columns[net.offset + c] = f"{out}[s * {width} + {int(v)}]" if kind == "o" else repr(v)

    def load_body(name: str, j: int) -> str:
        return columns[j] if name == "r" and spec.networks else load(name, j)

    outs = [o for key in ("u_nom", "A", "b", "h") for o in step.outputs[key]]
    lines, exprs = emit_body(step.program, outs, "c", load_body, "v")
    body = [*lines, f"double* o = out + i * {lay.width};"]
    body += [f"o[{k}] = {e};" for k, e in enumerate(exprs)]
    q, m = spec.q, spec.m
    a0, b0, u0 = lay.offset("A"), lay.offset("b"), lay.offset("u_nom")
    finite = " && ".join(f"isfinite(o[{k}])" for k in range(u0, b0 + q))  # k, A, b: a NaN k breaks the QP too
    body.append(f"if (!({finite}) && i < bad) bad = i;")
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
                    f"o[{lay.offset('status')}] = s; if (s == {dense_qp.FAILED} && i < bad) bad = i; }}")
    if spec.qp is not None:
        body.append(f"infeasible += o[{lay.offset('status')}] != 0.0;")
    if rk4 is not None:
        u_off = lay.offset("u")

        def load_rk4(name: str, j: int) -> str:
            return f"o[{u_off + j}]" if name == "u" else load(name, j)

        rk_lines, rk_exprs = emit_body(rk4.program, rk4.outputs["x_next"], "c", load_rk4, "w")
        body += ["{", *rk_lines, *(f"o[{lay.offset('x_next') + k}] = {e};" for k, e in enumerate(rk_exprs)), "}"]
    lb, ub = _box(spec)
    params = ", ".join(f"const double* restrict {name}" for name in spec.arguments)
    head, loop = [], ["    for (int64_t i = lo; i < hi; ++i) {", *("        " + line for line in body), "    }"]
    if spec.networks:
        head, loop = _tiled(spec, load, body)
    # states are independent: the range may be split over threads (`threads.set_threads`); the first bad state
    # is the least index, so the result is the same on any number of threads. Below the threshold no OpenMP
    # region opens at all: an `omp parallel if(0)` still costs about 1 µs, most of a one-state call.
    least = MIN_TILES_PER_THREAD * network.TILE if spec.networks else MIN_STATES_PER_THREAD
    align = network.TILE if spec.networks else 1
    names = ", ".join(spec.arguments)
    return "\n".join([
        C_PRELUDE, closed_form.C_SOURCE, *([dense_qp.DENSE_QP_C] if spec.qp == "dense" else []), *head, THREADS_C,
        "#ifdef _OPENMP", "#include <omp.h>", "#endif",
        f"static const double LB[{m}] = {{{', '.join(map(_c_float, lb))}}};",
        f"static const double UB[{m}] = {{{', '.join(map(_c_float, ub))}}};",
        f"__attribute__((noinline)) static int64_t hocbf_range(int64_t lo, int64_t hi, {params}, "
        "double* restrict out, int64_t* restrict infeasible_out) {",
        "    (void)LB; (void)UB; " + " ".join(f"(void){name};" for name in spec.arguments),  # -Wextra: none unused
        "    int64_t bad = INT64_MAX, infeasible = 0;",
        *loop,
        "    *infeasible_out = infeasible;",
        "    return bad;",
        "}",
        f"int64_t hocbf_step(int64_t B, {params}, double* restrict out) {{",
        "    int64_t bad = INT64_MAX, infeasible = 0;",
        "#ifdef _OPENMP",
        f"    if (hocbf_threads > 1 && B >= {least} * hocbf_threads) {{",
        "        #pragma omp parallel num_threads(hocbf_threads) reduction(min:bad) reduction(+:infeasible)",
        "        {",
        "            const int64_t nt = omp_get_num_threads(), id = omp_get_thread_num();",
        f"            const int64_t chunk = ((B + nt - 1) / nt + {align - 1}) / {align} * {align};",
        "            const int64_t lo = id * chunk < B ? id * chunk : B, hi = lo + chunk < B ? lo + chunk : B;",
        "            if (lo < hi) {",
        f"                int64_t n_inf = 0; const int64_t b = hocbf_range(lo, hi, {names}, out, &n_inf);",
        "                bad = b < bad ? b : bad; infeasible += n_inf;",
        "            }",
        "        }",
        "        return bad != INT64_MAX ? bad : -1 - infeasible;",
        "    }",
        "#endif",
        f"    bad = hocbf_range(0, B, {names}, out, &infeasible);",
        "    return bad != INT64_MAX ? bad : -1 - infeasible;",
        "}",
    ])


#: a kernel's loop runs on threads only where each gets this many states (tiles of `network.TILE`
#: states with a fused network): below, starting threads costs more than it saves
MIN_STATES_PER_THREAD = 2048
MIN_TILES_PER_THREAD = 1
#: the thread count every kernel library reads (``hocbf_set_threads``, see `threads`)
THREADS_C = r"""
static int hocbf_threads = 1;
void hocbf_set_threads(int n) { hocbf_threads = n > 0 ? n : 1; }
"""


def c_network_width(net) -> int:
    """The padded output width of a fused network (of each member of an ensemble)."""
    dense = net.dense.members[0] if isinstance(net.dense, network.DenseEnsemble) else net.dense
    return network.padded(dense.widths[-1])


def _tiled(spec: StepSpec, load: Callable[[str, int], str], body: list[str]) -> tuple[list[str], list[str]]:
    """The networks' C and the loop over tiles of `network.TILE` states: features, layers, then ``body``."""
    head = [network.C_SOURCE]
    loop = [f"    for (int64_t i0 = lo; i0 < hi; i0 += {network.TILE}) {{",
            f"        const int64_t nt = hi - i0 < {network.TILE} ? hi - i0 : {network.TILE};"]
    features, calls, offset = [], [], 0
    for j, net in enumerate(spec.networks):
        ensemble = isinstance(net.dense, network.DenseEnsemble)
        members = net.dense.members if ensemble else [net.dense]
        names = [f"{j}_{k}" for k in range(len(members))] if ensemble else [str(j)]
        for name, member in zip(names, members):
            source, k_in, n_out, offset = network.c_network(name, member, offset)
            head.append(source)
            loop.append(f"        double O{name}[{network.TILE * n_out}] __attribute__((aligned(64)));")
            calls.append(f"        hocbf_net{name}(ns, Z{j}, O{name}, w);")
        loop.append(f"        double Z{j}[{network.TILE * k_in}] __attribute__((aligned(64))) = {{0}};")
        if ensemble:  # the members' outputs combined into the residual's row (`network.c_ensemble`)
            head.append(network.c_ensemble(j, net.dense, n_out))
            loop.append(f"        double R{j}[{network.TILE * len(net.dense.columns)}];")
            calls += [f"        {{ const double* Os[{len(members)}] = {{{', '.join(f'O{n}' for n in names)}}};",
                      f"          hocbf_ens{j}(nt, Os, R{j}); }}"]
        lines, exprs = emit_body(net.features.program, net.features.outputs["z"], "c", load, f"z{j}_")
        features += ["{", *lines, *(f"Z{j}[s * {k_in} + {c}] = {e};" for c, e in enumerate(exprs)), "}"]
    loop += ["        for (int64_t s = 0; s < nt; ++s) {", "            const int64_t i = i0 + s;",
             *("            " + line for line in features), "        }"]
    loop.append("        const int64_t ns = (nt + 3) & ~(int64_t)3;  /* whole micro-kernel blocks of 4 states */")
    loop += calls
    loop += ["        for (int64_t s = 0; s < nt; ++s) {", "            const int64_t i = i0 + s;",
             *("            " + line for line in body), "        }", "    }"]
    return head, loop


CFunction = Callable[..., int]


def c_kernel(spec: StepSpec, step: Traced, rk4: Traced | None = None) -> CFunction:
    """The compiled ``hocbf_step`` (``(B, *input pointers, out pointer) → code``, see `c_source`)."""
    lib = build(c_source(spec, step, rk4))
    threads.adopt(lib)
    fn = lib.hocbf_step
    fn.argtypes = [ctypes.c_int64] + [ctypes.c_void_p] * (len(spec.arguments) + 1)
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
            u, status, slack = closed_form.solve_row(u_nom, A, b[0], lb, ub, spec.rho)
        elif spec.qp == "scalar":
            u, status, slack = closed_form.solve_scalar(u_nom[0], A, b, lb[0], ub[0], spec.rho)
        else:
            return u_nom, A, b, h
        return u_nom, A, b, h, u, [status], slack

    run.source = source  # type: ignore[attr-defined]
    return run
