"""Gradients through the generated filter: a generated VJP of the rows, and the QP's adjoint on its active set.

The forward pass is the generated kernel itself (its ``u`` exact). The backward pass has two parts:

* **The QP** ``min ½‖u − k‖² s.t. C u >= d`` (the rows ``A u >= b``, then the box faces) is differentiated
  implicitly on the active set ``W`` of its solution, as in OptNet: ``u = k + C_Wᵀλ``, ``C_W u = d_W``. For an
  upstream ``v = ∂L/∂u`` with ``w = (C_W C_Wᵀ)⁻¹ C_W v`` and ``z = v − C_Wᵀ w`` (``v`` projected off the active
  rows): ``∂L/∂k = z``, ``∂L/∂d_W = w`` and ``∂L/∂C_W = λ zᵀ − w uᵀ`` (`qp_adjoint`). ``W`` is read off the
  solution: the rows tight at ``u`` (relative to their scale) whose multiplier is positive. A weakly active row
  (tight, multiplier 0) is left out: the one-sided gradient in which it stays inactive. Dependent active rows
  (a duplicate) keep the first of them, in the rows' order (rows, then box faces): finite, never NaN.
  A relaxed state (least violation or slack) gets the gradient of the relaxed problem, from the filter's
  torch backend on its rows (the value stays the kernel's); one at a vertex of the box (every input on a face)
  gets 0, its derivative, without that solve.
* **The rows** ``(u_nom, A, b, h)`` as functions of the state ``x``, the remainders ``r``, the nominal input
  ``k`` and the run-time parameters ``p``: `torch.func.vjp` of the traced step (reverse mode over the jet's
  forward mode), traced once into straight-line code and compiled to C like the step (`build_vjp`), and
  checked against autograd of the autodiff filter on sample states; where it cannot be traced, the same VJP
  runs in torch.
"""
from __future__ import annotations

import ctypes
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from ..chain import sample_states
from ..qp import OPTIMAL, QPProblem
from .cbuild import BuildError, build, c_source
from .program import C_PRELUDE, TraceError, emit_body
from .step import exact_arity, remainders, step_function
from .trace import trace
from .validate import VALIDATION_TOL, relative_error

if TYPE_CHECKING:
    from ..safety_filter import SafetyFilter
    from .plan import Kernel

#: a row counts as tight where ``|c·u − d|`` is below this, relative to ``|c|·|u| + |d|``
TIGHT = 1e-9
#: a tight row is active where its multiplier's correction ``λ|c|`` exceeds this, relative to ``|u| + |k|``
ACTIVE = 1e-10
#: an active row with sin² <= DEP of itself outside the span of the active rows before it is dependent: dropped
DEP = 1e-14
#: the inputs the rows are differentiated with respect to, in the kernel's order (``t`` is not)
WRT = ("x", "r", "k", "p")


@dataclass
class VJP:
    """The rows' VJP ``(inputs, ∂L/∂(u_nom, A, b, h)) → ∂L/∂(x, r, k, p)`` of one kernel, in C or in torch."""

    inputs: dict[str, int]
    wrt: tuple[str, ...]
    c: Any | None
    torch_fn: Any
    q: int
    m: int
    #: why the VJP runs in torch, where it does (``None``: generated C)
    why_torch: str | None = None

    def __call__(self, values: dict[str, Tensor], cotangents: tuple[Tensor, Tensor, Tensor, Tensor]
                 ) -> dict[str, Tensor]:
        """``∂L/∂`` each name of `wrt`, per state (``p``: summed over the batch)."""
        B = values["x"].shape[0]
        if self.c is None:
            return self._torch(values, cotangents)
        widths = [max(self.inputs[name], 1) for name in self.wrt]
        out = torch.empty(B, sum(widths), dtype=torch.float64)
        args = [values[name].contiguous() for name in self.inputs]
        cots = [c.reshape(B, -1).to(torch.float64).contiguous() for c in cotangents]
        self.c(B, *[a.data_ptr() for a in args], *[c.data_ptr() for c in cots], out.data_ptr())
        grads, off = {}, 0
        for name, w in zip(self.wrt, widths):
            g = out[:, off:off + w]
            grads[name] = g.sum(0) if name == "p" else g
            off += w
        return grads

    def _torch(self, values: dict[str, Tensor], cotangents: tuple[Tensor, ...]) -> dict[str, Tensor]:
        """The same VJP by autograd of the batched step (``p``: one shared vector)."""
        B = values["x"].shape[0]
        with torch.enable_grad():
            leaves = {name: values[name].detach().requires_grad_(True) for name in self.wrt}
            args = [leaves.get(name, values[name]) for name in self.inputs]
            if "p" in self.inputs:
                args[list(self.inputs).index("p")] = leaves["p"].reshape(1, -1)
            outs = self.torch_fn(*args)
            pairs = [(o, c.reshape(o.shape).to(o)) for o, c in zip(outs, cotangents) if o.requires_grad]
            grads = torch.autograd.grad([o for o, _ in pairs], list(leaves.values()), [c for _, c in pairs],
                                        allow_unused=True)
        return {name: torch.zeros_like(leaves[name]) if g is None else g for name, g in zip(leaves, grads)}


def build_vjp(source: SafetyFilter, kernel: Kernel) -> VJP:
    """The VJP of ``kernel``'s rows: traced and compiled (C), checked on sample states, else in torch."""
    from ..params import RunTimeParams

    spec = kernel.spec
    inputs = dict(spec.inputs)
    wrt = tuple(name for name in WRT if name in inputs)
    params = RunTimeParams.of(source) if "p" in inputs else None
    q, m = spec.q, spec.m
    in_torch = step_function(source, list(inputs), params)  # the batched step, for the check and the fallback
    why = None
    for functional in ((False,) if params is not None else (False, True)):
        try:
            fn = _compiled_vjp(step_function(source, list(inputs), params, functional), inputs, wrt, q, m)
        except (TraceError, BuildError) as exc:
            why = f"its VJP does not trace ({exc})"
            continue
        vjp = VJP(inputs, wrt, fn, in_torch, q, m)
        problem = _disagreement(source, kernel, vjp)
        if problem is None:
            return vjp
        why = problem
    return VJP(inputs, wrt, None, in_torch, q, m, why)


def _compiled_vjp(step, inputs: dict[str, int], wrt: tuple[str, ...], q: int, m: int):
    """``hocbf_vjp(B, *inputs, gu, gA, gb, gh, out)`` in C: one state's VJP, traced."""
    names = list(inputs)
    cotangents = {"gu": m, "gA": q * m, "gb": q, "gh": q}

    def vjp(*args: Tensor) -> tuple[Tensor, ...]:
        given = dict(zip([*names, *cotangents], args))

        def rows(*ws: Tensor) -> tuple[Tensor, ...]:
            call = dict(given, **dict(zip(wrt, ws)))
            return step(*[call[name] for name in names])

        _, pull = torch.func.vjp(rows, *[given[name] for name in wrt])
        return pull((given["gu"], given["gA"].reshape(1, q, m), given["gb"], given["gh"]))

    every = {**inputs, **cotangents}
    traced = trace(exact_arity(vjp, len(every)), every, [f"g_{name}" for name in wrt])
    outs = [o for name in wrt for o in traced.outputs[f"g_{name}"]]
    shared = {"p"}

    def load(name: str, j: int) -> str:
        w = every[name]
        if name in shared:
            return f"{name}[{j}]"
        return f"{name}[i * {w} + {j}]" if w else f"{name}[i]"

    lines, exprs = emit_body(traced.program, outs, "c", load, "v")
    params = ", ".join(f"const double* restrict {name}" for name in every)
    width = len(outs)
    source = "\n".join([
        C_PRELUDE,
        f"int64_t hocbf_vjp(int64_t B, {params}, double* restrict out) {{",
        "    " + " ".join(f"(void){name};" for name in every),
        "    for (int64_t i = 0; i < B; ++i) {",
        *("        " + line for line in lines),
        f"        double* o = out + i * {width};",
        *(f"        o[{k}] = {e};" for k, e in enumerate(exprs)),
        "    }",
        "    return 0;",
        "}",
    ])
    lib = build(source)
    fn = lib.hocbf_vjp
    fn.argtypes = [ctypes.c_int64] + [ctypes.c_void_p] * (len(every) + 1)
    fn.restype = ctypes.c_int64
    fn._hocbf_lib = lib
    return fn


def _disagreement(source: SafetyFilter, kernel: Kernel, vjp: VJP) -> str | None:
    """Why the compiled VJP differs from its torch form on seeded sample states (``None``: it agrees)."""
    x, t = sample_states(source.system, n=16, seed=11)
    g = torch.Generator().manual_seed(3)
    q, m, B = kernel.spec.q, kernel.spec.m, len(x)
    values = {"x": x, "t": t}
    try:
        with torch.no_grad():
            if "r" in vjp.inputs:
                values["r"] = remainders(source, x, t)
            if "k" in vjp.inputs:
                values["k"] = torch.randn(B, m, generator=g, dtype=torch.float64)
            if "p" in vjp.inputs:
                values["p"] = kernel.params.vector()
        cot = tuple(torch.randn(B, w, generator=g, dtype=torch.float64) for w in (m, q * m, q, q))
        want = vjp._torch(values, cot)
    except Exception:  # noqa: BLE001 - states where the model itself fails say nothing of the trace
        return None
    got = vjp(values, cot)
    for name in vjp.wrt:
        rows = 1 if name == "p" else B
        err = relative_error(got[name].reshape(rows, -1), want[name].reshape(rows, -1))
        if not err <= VALIDATION_TOL:
            return f"its generated VJP's gradient for {name} differs from autograd's by {err:.3g} on sample states"
    return None


def qp_adjoint(u: Tensor, k: Tensor, A: Tensor, b: Tensor, lb: Tensor | None, ub: Tensor | None, v: Tensor
               ) -> tuple[Tensor, Tensor, Tensor]:
    """``∂L/∂k: (B, m)``, ``∂L/∂A: (B, q, m)``, ``∂L/∂b: (B, q)`` of the QP's solution ``u: (B, m)`` for
    ``v = ∂L/∂u: (B, m)`` (see the module's docstring); ``lb, ub: (B, m)`` or ``None``."""
    B, q, m = A.shape
    eye = torch.eye(m, dtype=u.dtype).expand(B, m, m)
    inf = torch.full((B, m), torch.inf, dtype=u.dtype)
    lb = -inf if lb is None else lb.expand(B, m)
    ub = inf if ub is None else ub.expand(B, m)
    C = torch.cat([A, eye, -eye], 1)
    d = torch.cat([b, lb, -ub], 1)
    valid = torch.isfinite(d)
    d = torch.where(valid, d, 0.0)
    Cu = (C @ u[..., None])[..., 0]
    size = (C.abs() @ u.abs()[..., None])[..., 0] + d.abs()
    tight = valid & ((Cu - d).abs() <= TIGHT * size)
    norm = torch.linalg.vector_norm(C, dim=-1)
    scale = (u.abs().amax(1) + k.abs().amax(1))[:, None]
    tight = _independent(C, tight)
    lam = _gram_solve(C, tight, (C @ (u - k)[..., None])[..., 0])
    active = tight & (lam * norm > ACTIVE * scale)
    lam = torch.where(active, _gram_solve(C, active, (C @ (u - k)[..., None])[..., 0]), 0.0)
    w = torch.where(active, _gram_solve(C, active, (C @ v[..., None])[..., 0]), 0.0)
    z = v - (C.mT @ w[..., None])[..., 0]
    gC = lam[..., None] * z[:, None, :] - w[..., None] * u[:, None, :]
    return z, gC[:, :q], w[:, :q]


def _independent(C: Tensor, rows: Tensor) -> Tensor:
    """``rows: (B, c)`` less each row dependent on the ones kept before it (sin² <= `DEP`): Gram–Schmidt, in
    the rows' order (a loop over the c rows, not over states)."""
    B, c, m = C.shape
    basis = torch.zeros(B, 0, m, dtype=C.dtype)
    kept = torch.zeros_like(rows)
    for j in range(c):
        cj = C[:, j]
        r = cj - (basis.mT @ (basis @ cj[..., None]))[..., 0]
        rr, cc = (r * r).sum(1), (cj * cj).sum(1)
        keep = rows[:, j] & (rr > DEP * cc)
        kept[:, j] = keep
        unit = torch.where(keep[:, None], r / rr.clamp_min(torch.finfo(C.dtype).tiny).sqrt()[:, None], 0.0)
        basis = torch.cat([basis, unit[:, None]], 1)
    return kept


def _gram_solve(C: Tensor, active: Tensor, rhs: Tensor) -> Tensor:
    """``(C_W C_Wᵀ)⁻¹ rhs_W`` on the independent ``active: (B, c)`` rows (0 elsewhere)."""
    Cw = C * active[..., None]
    G = Cw @ Cw.mT + torch.diag_embed((~active).to(C))
    return torch.linalg.solve(G, torch.where(active, rhs, 0.0)[..., None])[..., 0]


@lru_cache(maxsize=64)
def adjoint_kernel(m: int, q: int):
    """``hocbf_adjoint(B, u, k, A, b, lb, ub, v, gk, gA, gb)``: `qp_adjoint` in C for ``m`` inputs and ``q`` rows
    (``lb, ub: (B, m)``, infinite where a face is absent)."""
    source = "\n".join([
        C_PRELUDE,
        f"#define HOCBF_ADJ_MAXQ {q}", f"#define HOCBF_ADJ_MAXM {m}", f"#define HOCBF_ADJ_TIGHT {TIGHT!r}",
        f"#define HOCBF_ADJ_ACTIVE {ACTIVE!r}", f"#define HOCBF_ADJ_DEP {DEP!r}",
        c_source("adjoint.c"),
        "int64_t hocbf_adjoint(int64_t B, const double* restrict u, const double* restrict k,",
        "                      const double* restrict A, const double* restrict b, const double* restrict lb,",
        "                      const double* restrict ub, const double* restrict v, double* restrict gk,",
        "                      double* restrict gA, double* restrict gb) {",
        "    for (int64_t i = 0; i < B; ++i)",
        f"        hocbf_qp_adjoint({m}, {q}, u + i * {m}, k + i * {m}, A + i * {q * m}, b + i * {q}, lb + i * {m},",
        f"                         ub + i * {m}, v + i * {m}, gk + i * {m}, gA + i * {q * m}, gb + i * {q});",
        "    return 0;",
        "}",
    ])
    lib = build(source)
    fn = lib.hocbf_adjoint
    fn.argtypes = [ctypes.c_int64] + [ctypes.c_void_p] * 10
    fn.restype = ctypes.c_int64
    fn._hocbf_lib = lib
    return fn


def c_qp_adjoint(u: Tensor, k: Tensor, A: Tensor, b: Tensor, lb: Tensor | None, ub: Tensor | None, v: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor]:
    """`qp_adjoint` by `adjoint_kernel` (float64; ``lb, ub: (B, m)`` or ``(m,)`` or ``None``)."""
    B, q, m = A.shape
    box = [torch.full((B, m), sign * math.inf, dtype=torch.float64) if side is None else side.to(torch.float64)
           .expand(B, m) for side, sign in ((lb, -1), (ub, 1))]
    ins = [t.to(torch.float64).contiguous() for t in (u, k, A, b, *box, v)]
    gk, gA, gb = torch.empty(B, m, dtype=torch.float64), torch.empty(B, q, m, dtype=torch.float64), \
        torch.empty(B, q, dtype=torch.float64)
    adjoint_kernel(m, q)(B, *[t.data_ptr() for t in ins], gk.data_ptr(), gA.data_ptr(), gb.data_ptr())
    return gk, gA, gb


class AdjointQP(torch.autograd.Function):
    """An exact QP solution ``u`` (computed elsewhere) as a function of ``(k, A, b)``, backward by `qp_adjoint`
    in C (the box ``lb, ub`` a constant)."""

    @staticmethod
    def forward(ctx, u: Tensor, k: Tensor, A: Tensor, b: Tensor, lb: Tensor | None, ub: Tensor | None):  # type: ignore[override]
        u = u.detach().clone()
        ctx.save_for_backward(u, k.detach(), A.detach(), b.detach())
        ctx.box = (lb, ub)
        return u

    @staticmethod
    def backward(ctx, v):  # type: ignore[override]
        u, k, A, b = ctx.saved_tensors
        gk, gA, gb = c_qp_adjoint(u, k, A, b, *ctx.box, v)
        return None, gk.to(k.dtype), gA.to(A.dtype), gb.to(b.dtype), None, None


def with_adjoint(u0: Tensor, status: Tensor, k: Tensor, A: Tensor, b: Tensor, lb: Tensor | None, ub: Tensor | None,
                 relaxed_solve) -> Tensor:
    """``u0: (B, m)``, an exact solution of the QP with statuses ``status: (B,)``, with the graph to ``(k, A, b)``:
    the adjoint on the optimal states, ``relaxed_solve(indices)``'s gradient (a differentiable solve of those
    states' relaxed QP) on the others; the values stay ``u0``'s."""
    u = AdjointQP.apply(u0, k, A, b, lb, ub)
    relaxed = status != OPTIMAL
    if not bool(relaxed.any()):
        return u
    # a relaxed state whose u sits on a box face in every input is at a vertex of the box: it stays there under
    # a small change of k, A, b (the gradient is 0), and needs no relaxed solve
    on_face = torch.zeros_like(u0, dtype=torch.bool)
    for side in (lb, ub):
        if side is not None:
            side = side.to(u0).expand_as(u0)
            on_face |= torch.isfinite(side) & ((u0 - side).abs() <= TIGHT * (1 + side.abs()))
    vertex = torch.nonzero(relaxed & on_face.all(1)).flatten()
    if vertex.numel():
        u = u.index_put((vertex,), u0[vertex])
    moving = torch.nonzero(relaxed & ~on_face.all(1)).flatten()
    if moving.numel():
        solved = relaxed_solve(moving)
        u = u.index_put((moving,), u0[moving].to(solved) + (solved - solved.detach()))
    return u


class Rows(torch.autograd.Function):
    """``(x, r, k, p) → (u_nom, A, b, h)`` by the generated kernel, backward by `VJP`; ``plan.out`` keeps the
    kernel's whole output row (its fused ``u`` and status)."""

    @staticmethod
    def forward(ctx, plan: Plan, x: Tensor, r: Tensor | None, k: Tensor | None, p: Tensor | None):  # type: ignore[override]
        out = plan.execute()  # a fresh buffer: autograd keeps it
        if out is None:
            raise _NonFinite()
        plan.out = out
        ctx.plan = plan
        off, q, m, B = plan.kernel.offsets, plan.kernel.spec.q, plan.kernel.spec.m, x.shape[0]
        fields = (out[:, off["u_nom"]:off["u_nom"] + m], out[:, off["A"]:off["A"] + q * m].reshape(B, q, m),
                  out[:, off["b"]:off["b"] + q], out[:, off["h"]:off["h"] + q])
        return tuple(f.clone() for f in fields)

    @staticmethod
    def backward(ctx, g_unom, gA, gb, gh):  # type: ignore[override]
        plan: Plan = ctx.plan
        cot = tuple(torch.zeros(s, dtype=torch.float64) if g is None else g
                    for g, s in zip((g_unom, gA, gb, gh), plan.cotangent_shapes()))
        grads = plan.vjp(plan.values, cot)
        return (None, *(grads.get(name) if name in grads and plan.wants[name] else None for name in WRT))


class _NonFinite(Exception):
    """The kernel met a non-finite row: the autodiff filter names the state."""


@dataclass
class Plan:
    """One differentiable call: the kernel, its inputs' values, which of them want a gradient, the VJP."""

    kernel: Kernel
    vjp: VJP
    values: dict[str, Tensor]
    #: the kernel's output rows ``(B, width)`` on a fresh buffer, ``None`` on a non-finite row
    execute: Callable[[], Tensor | None]
    wants: dict[str, bool]
    out: Tensor | None = None

    def cotangent_shapes(self) -> list[tuple[int, ...]]:
        B, q, m = self.values["x"].shape[0], self.kernel.spec.q, self.kernel.spec.m
        return [(B, m), (B, q, m), (B, q), (B, q)]


def differentiable_rows(kernel: Kernel, vjp: VJP, values: dict[str, Tensor], graph: dict[str, Tensor],
                        execute: Callable[[], Tensor | None]) -> tuple[tuple[Tensor, ...], Tensor] | None:
    """``(u_nom, A, b, h)`` with their graph to ``graph``'s tensors, and the kernel's output rows from
    ``execute()`` (``None``: a non-finite row)."""
    wants = {name: name in graph and graph[name].requires_grad for name in WRT}
    plan = Plan(kernel, vjp, values, execute, wants)
    try:
        rows = Rows.apply(plan, graph.get("x", values["x"]), graph.get("r"), graph.get("k"), graph.get("p"))
    except _NonFinite:
        return None
    return rows, plan.out  # type: ignore[return-value]


def fused_u(out: Tensor, kernel: Kernel, rows: tuple[Tensor, ...], source: SafetyFilter) -> tuple[Tensor, Tensor]:
    """The fused QP's ``u: (B, m)`` with its graph to the rows, and the statuses ``(B,)``: the adjoint on the
    optimal states, the torch backend's relaxed solve's gradient on the relaxed ones (values: the kernel's)."""
    off, spec = kernel.offsets, kernel.spec
    u0 = out[:, off["u"]:off["u"] + spec.m]
    status = out[:, off["status"]].to(torch.int64)
    u_nom, A, b, _ = rows
    box = [None if side is None else torch.tensor([float(v) for v in side], dtype=torch.float64)
           for side in (spec.lb, spec.ub)]
    relaxed_qp = torch_backend(source.solver)

    def relaxed(i: Tensor) -> Tensor:
        lb, ub = (None if side is None else side.expand(len(i), spec.m) for side in box)
        return relaxed_qp(QPProblem(u_nom[i], A[i], b[i], lb, ub)).u

    return with_adjoint(u0, status, u_nom, A, b, *box, relaxed), status


def torch_backend(solver):
    """``solver`` where it is differentiable (torch), else the ``active-set`` backend with its policy: the relaxed
    states' gradient (their least-violation or slack solution is the same for every exact backend)."""
    if getattr(solver, "differentiable", True):
        return solver
    from ..registry import make_solver

    return make_solver("active-set", policy=getattr(solver, "policy", "least-violation"),
                       slack_weight=getattr(solver, "slack_weight", 1e6))
