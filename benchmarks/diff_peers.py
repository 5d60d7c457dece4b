"""hocbf's differentiable QP against qpth and cvxpylayers in one process: batched QPs, forward and backward.

    pip install -e ".[bench]" cvxpylayers && pip install --no-deps qpth   # quadprog (the test extra): the check
    python benchmarks/diff_peers.py [--batch 1000] [--reps 5] [--json out.json]

Every method solves the same ``B`` random QPs ``u* = argmin ½‖u − k‖² s.t. A u >= b, lb <= u <= ub`` (float64,
seeded) of each size ``rows × inputs`` in (6, 2), (8, 4), (12, 6), (16, 8): each has a known optimum ``u0``
(``k`` is drawn from the KKT conditions at ``u0``: 1 to ``m`` rows, and on some states a box face, bind with
multipliers in [0.5, 1.5]; every other row has a slack in [0.1, 1]), so the active set is strict and the
gradient unique. The loss is ``Σ u*·w`` for a fixed random ``w``, differentiated to ``A``, ``b`` and ``k``.
Methods: hocbf's torch ``active-set`` backend (``make_solver("active-set")(QPProblem(k, A, b, lb, ub))``, as
the tests call it); ``hocbf.qp_layer`` (the dense QP in C forward, the adjoint on its active set in C backward);
qpth's ``QPFunction`` (defaults) on ``Q = I, p = −k, G = [−A; I; −I], h = [−b; ub; −lb]``;
cvxpylayers' ``CvxpyLayer`` (its default, diffcp with SCS, serial) with parameters ``A, b, k, lb, ub``, at
SCS's own tolerance (1e-4) and at 1e-8.
Timed per batch, the median of ``--reps`` runs after a warm-up: the forward under ``torch.no_grad`` and the
forward + backward (``loss.backward()`` from fresh leaves, the conversion to each peer's form included;
building a layer, cvxpylayers' canonicalization and the first import, is reported as set-up). Errors are
``max |x − ref|`` over the batch relative to ``1 + max |ref|`` (the table adds the median state's), against
hocbf's active set in float64, which is itself checked: its ``u`` against quadprog and ``u0``, its gradients
against central differences of quadprog's ``u*`` on a few states (hocbf's row shows those errors, marked †).
A method that fails on a size is recorded with its error and the run goes on. Everything runs on one thread
(torch, BLAS, and diffcp's thread pool). qpth 0.0.18 declares ``numpy<2``: a plain ``pip install qpth`` downgrades
numpy and breaks jax and pandas, hence ``--no-deps`` (it needs only torch and numpy).
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch import Tensor  # noqa: E402

from hocbf import make_solver  # noqa: E402
from hocbf.qp import OPTIMAL, QPProblem  # noqa: E402

sys.path.append(str(Path(__file__).resolve().parents[1] / "tests"))
from reference_qp import solve as quadprog_solve  # noqa: E402
from reference_qp import solve_batch as quadprog_batch  # noqa: E402

SIZES = ((6, 2), (8, 4), (12, 6), (16, 8))
DT = torch.float64
#: central-difference step of the reference's gradient check
FD_EPS = 1e-6
GRADS = ("k", "b", "A")
#: SCS's tolerance in the second cvxpylayers row (its default is 1e-4)
TIGHT = 1e-8

#: a layer: ``(k, A, b, lb, ub) -> u: (B, m)``, differentiable in ``k, A, b``
Layer = Callable[[Tensor, Tensor, Tensor, Tensor, Tensor], Tensor]


def problems(B: int, q: int, m: int, seed: int) -> dict[str, Tensor]:
    """``B`` feasible QPs with the known optimum ``u0``: ``k, A, b, lb, ub, u0`` and the loss weights ``w``."""
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, generator=g, dtype=DT)  # noqa: E731
    A = torch.randn(B, q, m, generator=g, dtype=DT)
    lb, ub = -1.0 - rand(B, m), 1.0 + rand(B, m)
    u0 = rand(B, m) - 0.5
    rows = torch.randint(1, m + 1, (B,), generator=g)  # rows that bind, 1..m
    active = torch.argsort(rand(B, q), 1) < rows[:, None]
    slack = torch.where(active, 0.0, 0.1 + 0.9 * rand(B, q))
    lam = torch.where(active, 0.5 + rand(B, q), 0.0)
    # on some states with fewer than m binding rows, one box face binds too
    face = (rows < m) & (rand(B) < 0.4)
    j = torch.randint(0, m, (B,), generator=g)
    upper = rand(B) < 0.5
    at = torch.nn.functional.one_hot(j, m).bool() & face[:, None]
    u0 = torch.where(at, torch.where(upper[:, None], ub, lb), u0)
    mu = torch.where(at, 0.5 + rand(B, m), 0.0)
    b = (A @ u0[..., None])[..., 0] - slack
    # stationarity at u0: u0 − k = Aᵀλ − μ (upper face) or Aᵀλ + μ (lower face)
    k = u0 - (A.mT @ lam[..., None])[..., 0] + torch.where(upper[:, None], mu, -mu)
    w = torch.randn(B, m, generator=g, dtype=DT)
    return {"k": k, "A": A, "b": b, "lb": lb, "ub": ub, "u0": u0, "w": w}


def hocbf_layer() -> Layer:
    """hocbf's torch active-set backend, called on a `QPProblem` as the tests call it."""
    solver = make_solver("active-set")

    def solve(k: Tensor, A: Tensor, b: Tensor, lb: Tensor, ub: Tensor) -> Tensor:
        result = solver(QPProblem(u_nom=k, A=A, b=b, lb=lb, ub=ub))
        if not bool((result.status == OPTIMAL).all()):
            raise RuntimeError(f"active-set: {int((result.status != OPTIMAL).sum())} states not OPTIMAL")
        return result.u
    return solve


def hocbf_qp_layer() -> Layer:
    """``hocbf.qp_layer``: the dense QP in C forward, its adjoint on the active set in C backward."""
    from hocbf import qp_layer

    return qp_layer


def qpth_layer() -> Layer:
    """qpth's ``QPFunction`` (its defaults) on ``Q = I, p = −k, G = [−A; I; −I], h = [−b; ub; −lb]``."""
    from qpth.qp import QPFunction

    fn = QPFunction()

    def solve(k: Tensor, A: Tensor, b: Tensor, lb: Tensor, ub: Tensor) -> Tensor:
        B, _, m = A.shape
        eye = torch.eye(m, dtype=A.dtype).expand(B, m, m)
        G = torch.cat([-A, eye, -eye], 1)
        h = torch.cat([-b, ub, -lb], 1)
        empty = torch.empty(0, dtype=A.dtype)
        return fn(torch.eye(m, dtype=A.dtype), -k, G, h, empty, empty)
    return solve


def cvxpylayers_layer(q: int, m: int, eps: float | None = None) -> Layer:
    """cvxpylayers' ``CvxpyLayer`` (diffcp with SCS, its default) on parameters ``A, b, k, lb, ub``, serial;
    SCS at its own tolerance (1e-4), or at ``eps`` (absolute and relative)."""
    import cvxpy as cp
    from cvxpylayers.torch import CvxpyLayer

    u = cp.Variable(m)
    A, b, k, lb, ub = cp.Parameter((q, m)), cp.Parameter(q), cp.Parameter(m), cp.Parameter(m), cp.Parameter(m)
    problem = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(u - k)), [A @ u >= b, u >= lb, u <= ub])
    assert problem.is_dpp()
    layer = CvxpyLayer(problem, parameters=[A, b, k, lb, ub], variables=[u])

    def solve(k: Tensor, A: Tensor, b: Tensor, lb: Tensor, ub: Tensor) -> Tensor:
        grad = torch.is_grad_enabled() and any(t.requires_grad for t in (k, A, b))
        # diffcp runs a thread per CPU unless told; its solve-only path takes no backward option
        args = {"n_jobs_forward": 1, **({"n_jobs_backward": 1} if grad else {})}
        if eps is not None:
            args["eps"] = eps
        return layer(A, b, k, lb, ub, solver_args=args)[0]
    return solve


def run(layer: Layer, data: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
    """``u*`` and the gradients of ``Σ u*·w`` to ``k, b, A``, from fresh leaves."""
    leaves = {name: data[name].clone().requires_grad_(True) for name in GRADS}
    u = layer(leaves["k"], leaves["A"], leaves["b"], data["lb"], data["ub"])
    (u * data["w"]).sum().backward()
    return u.detach(), {name: leaves[name].grad for name in GRADS}


def forward(layer: Layer, data: dict[str, Tensor]) -> Tensor:
    """``u*`` without a graph."""
    with torch.no_grad():
        return layer(data["k"], data["A"], data["b"], data["lb"], data["ub"])


def timed(fn: Callable[[], object], reps: int) -> float:
    """Seconds per call of ``fn()``: the median of ``reps`` calls after one warm-up call."""
    fn()
    runs = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - start)
    return statistics.median(runs)


def state_errors(x: Tensor | np.ndarray, ref: Tensor | np.ndarray) -> Tensor:
    """Per state, ``max |x − ref|`` relative to ``1 + max |ref|`` over the batch: ``(B,)``."""
    x, ref = torch.as_tensor(x, dtype=DT), torch.as_tensor(ref, dtype=DT)
    return (x - ref).abs().flatten(1).amax(1) / (1.0 + ref.abs().max())


def rel_error(x: Tensor | np.ndarray, ref: Tensor | np.ndarray) -> float:
    """``max |x − ref|`` relative to ``1 + max |ref|``."""
    return float(state_errors(x, ref).max())


def central_differences(data: dict[str, Tensor], i: int) -> dict[str, Tensor]:
    """``∂(u*·w)/∂k, b, A`` of state ``i`` by central differences of quadprog's ``u*``."""
    base = {name: data[name][i].numpy() for name in ("k", "A", "b", "lb", "ub")}
    w = data["w"][i].numpy()
    out = {}
    for name in GRADS:
        grad = np.zeros_like(base[name])
        for idx in np.ndindex(grad.shape):
            loss = []
            for sign in (1.0, -1.0):
                args = {key: value.copy() for key, value in base.items()}
                args[name][idx] += sign * FD_EPS
                u = quadprog_solve(args["k"], args["A"], args["b"], args["lb"], args["ub"])
                if u is None:
                    raise RuntimeError(f"quadprog: perturbed QP of state {i} infeasible")
                loss.append(float(u @ w))
            grad[idx] = (loss[0] - loss[1]) / (2 * FD_EPS)
        out[name] = torch.from_numpy(grad)
    return out


def check_reference(data: dict[str, Tensor], u: Tensor, grads: dict[str, Tensor], fd_states: int) -> dict:
    """The reference's errors: ``u`` against quadprog and ``u0``, the gradients against central differences."""
    ref, ok = quadprog_batch(*(data[name].numpy() for name in ("k", "A", "b", "lb", "ub")))
    states = list(range(min(fd_states, len(u))))
    fd = [central_differences(data, i) for i in states]
    grad_error = {name: rel_error(grads[name][states], torch.stack([f[name] for f in fd])) for name in GRADS}
    return {"u_vs_quadprog": rel_error(u[ok], ref[ok]), "quadprog_solved": int(ok.sum()),
            "u_vs_u0": rel_error(u, data["u0"]), "quadprog_vs_u0": rel_error(ref[ok], data["u0"][ok]),
            "fd_states": states, "grad_vs_fd": grad_error, "grad_vs_fd_max": max(grad_error.values())}


def measure(make: Callable[[], Layer], data: dict[str, Tensor], ref: tuple[Tensor, dict[str, Tensor]],
            reps: int) -> dict:
    """One method on one size: set-up, forward and forward + backward seconds, errors against ``ref``."""
    try:
        start = time.perf_counter()
        layer = make()
        setup = time.perf_counter() - start
        u, grads = run(layer, data)
        per_state = {g: state_errors(grads[g], ref[1][g]) for g in GRADS}
        worst = torch.stack(list(per_state.values())).amax(0)
        out = {"setup_s": setup, "u_error": rel_error(u, ref[0]),
               "u_error_median": float(state_errors(u, ref[0]).median()),
               "grad_error": {g: float(e.max()) for g, e in per_state.items()},
               "grad_error_max": float(worst.max()), "grad_error_median": float(worst.median())}
        out["forward_s"] = timed(lambda: forward(layer, data), reps)
        out["forward_backward_s"] = timed(lambda: run(layer, data), reps)
        return out
    except Exception as exc:  # noqa: BLE001 - a peer's failure is a result
        return {"error": f"{type(exc).__name__}: {exc}".replace("\n", " ")[:300]}


def size_row(q: int, m: int, batch: int, reps: int, fd_states: int, seed: int) -> dict:
    """Every method on the ``q × m`` QPs, with the reference and its check."""
    data = problems(batch, q, m, seed)
    hocbf = hocbf_layer()
    ref = run(hocbf, data)
    check = check_reference(data, *ref, fd_states)
    methods = {"hocbf active-set": measure(lambda: hocbf, data, ref, reps)}
    methods["hocbf active-set"].update(  # the reference itself: its errors are the independent checks'
        setup_s=0.0, u_error=check["u_vs_quadprog"], u_error_median=None, grad_error=check["grad_vs_fd"],
        grad_error_max=check["grad_vs_fd_max"], grad_error_median=None)
    methods["hocbf qp_layer"] = measure(hocbf_qp_layer, data, ref, reps)
    methods["qpth"] = measure(qpth_layer, data, ref, reps)
    methods["cvxpylayers"] = measure(lambda: cvxpylayers_layer(q, m), data, ref, reps)
    methods[f"cvxpylayers eps={TIGHT:g}"] = measure(lambda: cvxpylayers_layer(q, m, TIGHT), data, ref, reps)
    binding = ((data["A"] @ data["u0"][..., None])[..., 0] - data["b"]).abs() < 1e-12
    return {"problem": f"{q} × {m}", "rows": q, "inputs": m, "batch": batch,
            "binding_rows_mean": float(binding.sum(1).to(DT).mean()), "reference_check": check, "methods": methods}


def table(rows: list[dict]) -> str:
    """The markdown table of every size and method."""
    lines = ["| problem | method | forward ms | fwd+bwd ms | fwd+bwd ÷ hocbf qp_layer | u error | gradient error |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        base = r["methods"]["hocbf qp_layer"].get("forward_backward_s")
        for name, f in r["methods"].items():
            if "error" in f:
                lines.append(f"| {r['problem']} | {name} | failed: {f['error'].replace('|', '/')} | | | | |")
                continue
            ratio = f"{f['forward_backward_s'] / base:.1f}×" if base else "–"
            if name == "hocbf active-set":
                errors = f"{f['u_error']:.1e} † | {f['grad_error_max']:.1e} †"
            else:
                errors = (f"{f['u_error']:.1e} ({f['u_error_median']:.0e}) | "
                          f"{f['grad_error_max']:.1e} ({f['grad_error_median']:.0e})")
            lines.append(f"| {r['problem']} | {name} | {1e3 * f['forward_s']:.2f} | "
                         f"{1e3 * f['forward_backward_s']:.2f} | {ratio} | {errors} |")
    lines.append("")
    lines.append("Errors: the worst state (the median state), against hocbf's active set; the gradient's is the "
                 "largest of dL/dk, dL/db, dL/dA. † hocbf is the reference: its u error is against quadprog, its "
                 "gradient error against central differences of quadprog's u* on the first states.")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1000)
    parser.add_argument("--reps", type=int, default=5, help="timed repetitions per figure (after a warm-up)")
    parser.add_argument("--fd-states", type=int, default=3, help="states whose reference gradient is checked")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write every figure here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    rows = []
    for n, (q, m) in enumerate(SIZES):
        row = size_row(q, m, args.batch, args.reps, args.fd_states, args.seed + n)
        rows.append(row)
        c = row["reference_check"]
        print(f"{row['problem']}: reference u vs quadprog {c['u_vs_quadprog']:.1e} ({c['quadprog_solved']} of "
              f"{args.batch} solved), vs u0 {c['u_vs_u0']:.1e}, gradients vs central differences "
              f"{', '.join(f'{g} {e:.1e}' for g, e in c['grad_vs_fd'].items())} on states {c['fd_states']}; binding rows {row['binding_rows_mean']:.2f} per state",
              flush=True)
    print()
    print(table(rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "torch_threads": torch.get_num_threads(), "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
