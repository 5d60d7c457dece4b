"""A mutation check of the core: does the suite notice a plausible bug?

    python tools/mutate.py [--list] [--only NAME ...] [--group GROUP ...] [--timeout S] [--keep]

Each entry of `MUTATIONS` is one text substitution in one file of the package (the QP layer and its backends,
the jet, the HOCBF chain, the conformal margin, the plants, the least-violation driver), with the tests that
should catch it. The tree (``hocbf/``, ``plugins/``, ``tests/``, ``benchmarks/``, ``studies/``, ``docs/``,
``pyproject.toml``) of the committed HEAD (``--worktree``: the working tree as it is) is copied once into a
temporary folder; each mutation is applied there alone, its tests run
there (``PYTHONPATH`` puts the copy's ``hocbf`` and ``hocbf_plugins`` first), and the file is restored. The
working tree is never touched.

Before the mutations, every test selection runs once on the unmutated copy: a selection that fails there
(someone's work in progress) makes its mutations ``baseline-fails``, not ``killed``. Outcomes: ``killed``
(the tests failed), ``SURVIVED`` (they passed: a hole in the tests, or an equivalent mutation, said in
``note``), ``timeout`` (counted as killed), ``stale`` (the text to replace is no longer in the file: update
the entry). Exit status 1 when a mutation survived. Not run by CI: minutes of CPU.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COPIED = ("hocbf", "plugins", "tests", "benchmarks", "studies", "docs", "pyproject.toml", "README.md",
          "mkdocs.yml", "constraints.txt")


@dataclass(frozen=True)
class Mutation:
    """``old`` → ``new`` (the first occurrence) in ``path``; ``tests``: pytest arguments that should fail."""

    name: str
    group: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]
    note: str = ""


QP_PROPS = ("tests/test_properties_qp.py",)
CF = ("tests/test_properties_qp.py", "-k", "closed_form")
GENERAL = ("tests/test_properties_qp.py", "tests/test_dense_qp.py")
SOLVERS = ("tests/test_properties_qp.py", "tests/test_solvers.py")
CHAIN = ("tests/test_chain.py", "tests/test_properties.py", "tests/test_vector_barrier.py")
MARGIN = ("tests/test_learning_margin.py",)
PLANTS = ("tests/test_plants.py",)
MUJOCO = ("tests/test_mujoco_plant.py",)

MUTATIONS: tuple[Mutation, ...] = (
    # --- the closed form (one row) ---
    Mutation("closed-form: least violation takes the corner minimizing a·u", "qp", "plugins/closed_form.py",
             "        corner = torch.where(a > 0, ub, lb)\n", "        corner = torch.where(a > 0, lb, ub)\n", CF),
    Mutation("closed-form: feasibility from the corner minimizing a·u", "qp", "plugins/closed_form.py",
             "    corner = torch.where(a > 0, ub, lb).masked_fill(a == 0, 0.0)",
             "    corner = torch.where(a > 0, lb, ub).masked_fill(a == 0, 0.0)", CF),
    Mutation("closed-form: a negative multiplier where the row is inactive", "qp", "plugins/closed_form.py",
             "    return (t_j + step).clamp_min(0.0)", "    return t_j + step", CF),
    Mutation("closed-form: the slack weight multiplies instead of divides", "qp", "plugins/closed_form.py",
             "inv_rho = (~feasible).to(k.dtype) / (slack_weight or self.slack_weight)",
             "inv_rho = (~feasible).to(k.dtype) * (slack_weight or self.slack_weight)",
             ("tests/test_solvers.py", "tests/test_properties_qp.py")),
    Mutation("closed-form: the feasibility test without its tolerance scale", "qp", "plugins/closed_form.py",
             "best >= b - REL_TOL * torch.maximum(b.abs(), best.abs()).clamp_min(1.0)", "best >= b + 1e-6",
             CF),
    # --- the active set (several rows) ---
    Mutation("active-set: an infeasible state kept feasible", "qp", "plugins/active_set.py",
             "        feasible &= ~dead\n", "        pass\n", GENERAL + ("-k", "active_set or active")),
    Mutation("relax: the relaxed QP's weight inverted", "qp", "hocbf/relax.py",
             "P[m:, m:] *= 1.0 if pure else float(weight)", "P[m:, m:] *= 1.0 if pure else 1.0 / float(weight)",
             GENERAL),
    Mutation("active-set: no refinement of the KKT solve", "qp", "plugins/active_set.py",
             "    x, _ = _kkt(C, d, x0, active, x, lam)  # one step of iterative refinement\n", "",
             GENERAL, note="may be equivalent at float64 on these sizes"),
    # --- the QP layer: row scaling, violations, least violation ---
    Mutation("qp: rows not normalized", "qp", "hocbf/qp.py",
             "    return torch.where(plain > 0, plain, torch.ones_like(plain))", "    return torch.ones_like(plain)",
             GENERAL),
    Mutation("qp: violation clamped the wrong way", "qp", "hocbf/qp.py",
             "(problem.A.to(u) @ u[..., None])[..., 0]).clamp_min(0.0)",
             "(problem.A.to(u) @ u[..., None])[..., 0]).clamp_max(0.0)", SOLVERS + ("tests/test_dense_qp.py",)),
    Mutation("least violation: no proximal refinement", "lv", "hocbf/qp.py", "REFINE_STEPS = 1", "REFINE_STEPS = 0",
             GENERAL, note="the refinement shrinks a 1e-8 error: may be below the tests' tolerance"),
    Mutation("least violation: rows held at the larger of b and what stage 1 reached", "lv", "hocbf/qp.py",
             "bound = torch.minimum(b, reached)", "bound = torch.maximum(b, reached)", GENERAL,
             note="near-equivalent: stage 2 then fails and stage 1's refined u stands, which is already the least "
                  "intervention to O(eps^2) (eps = 1e-8)"),
    Mutation("least violation: stage 2 skipped (not the least intervention)", "lv", "hocbf/qp.py",
             "u[bad] = torch.where(ok, second.u.to(u1), u1)", "u[bad] = u1", GENERAL + ("tests/test_solvers.py",)),
    # --- the jet (Lie derivatives) ---
    Mutation("jet: lower orders lose their time derivative", "jet", "hocbf/jet.py",
             "(f(x, t), torch.ones_like(t))", "(f(x, t), torch.zeros_like(t))", CHAIN),
    Mutation("jet: the top order loses ∂_t", "jet", "hocbf/jet.py",
             "drift = (gx * (fx if gx.dim() == 2 else fx[:, None])).sum(-1) + gt",
             "drift = (gx * (fx if gx.dim() == 2 else fx[:, None])).sum(-1)", CHAIN),
    Mutation("jet: the learned Δ_r subtracted", "jet", "hocbf/jet.py",
             "drift = drift + delta[:, r - 1]", "drift = drift - delta[:, r - 1]",
             CHAIN + ("tests/test_reliability_properties.py", "tests/test_fastpath.py")),
    Mutation("jet: Δ shifted by one order", "jet", "hocbf/jet.py",
             "values[:, 1:] + delta[:, : r - 1]", "values[:, 1:] + delta[:, 1:r]",
             CHAIN + ("tests/test_reliability_properties.py", "tests/test_fastpath.py")),
    Mutation("jet: h^(r) = drift − gain·u", "jet", "hocbf/jet.py",
             "return self.drift + (self.gain", "return self.drift - (self.gain", CHAIN + MARGIN),
    # --- the chain ---
    Mutation("chain: ψ_j ignores c_j", "chain", "hocbf/chain.py",
             "return [d + c * a for d, a in zip(taylor.derivative(psi), comp)]",
             "return [d + a for d, a in zip(taylor.derivative(psi), comp)]", CHAIN),
    Mutation("chain: the ECBF's constants in the other order", "chain", "hocbf/chain.py",
             "c = sorted((-roots.real).tolist(), reverse=True)", "c = sorted((-roots.real).tolist())", CHAIN,
             note="the row is symmetric in c_1, c_2; the sets psi_j tell (test_ecbf_sets_take_the_largest_pole_first)"),
    Mutation("chain: the margin loosens b", "chain", "hocbf/chain.py", "            b = b + margin",
             "            b = b - margin", CHAIN + MARGIN + ("tests/test_fastpath.py",)),
    Mutation("chain: b with the wrong sign", "chain", "hocbf/chain.py", "            b = -series[0]",
             "            b = series[0]", CHAIN),
    Mutation("chain: the complex-pole ECBF row subtracts K·h", "chain", "hocbf/chain.py",
             "b = -(jet.drift + jet.values @", "b = -(jet.drift - jet.values @", CHAIN),
    # --- the conformal margin ---
    Mutation("margin: the rank ⌈n q⌉ instead of ⌈(n+1) q⌉", "margin", "hocbf/learning/margin.py",
             "k = min(n, math.ceil((n + 1) * quantile))", "k = min(n, math.ceil(n * quantile))", MARGIN),
    Mutation("margin: the score one rank lower", "margin", "hocbf/learning/margin.py",
             "return float(torch.sort(scores.flatten()).values[k - 1])",
             "return float(torch.sort(scores.flatten()).values[max(k - 2, 0)])", MARGIN),
    Mutation("margin: calibrated far from the boundary", "margin", "hocbf/learning/margin.py",
             "idx = torch.argsort(h.abs())[:k]", "idx = torch.argsort(-h.abs())[:k]", MARGIN),
    Mutation("margin: a trajectory scored by its smallest error", "margin", "hocbf/learning/margin.py",
             'reduce="amax"', 'reduce="amin"', MARGIN),
    Mutation("margin: a negative margin allowed", "margin", "hocbf/learning/margin.py",
             "eps = max(0.0, conformal_quantile(", "eps = min(0.0, conformal_quantile(", MARGIN),
    # --- the plants ---
    Mutation("model plant: the clock stands still", "plant", "hocbf/plant/model.py",
             "        self._t = self._t + dt\n", "        pass\n", PLANTS),
    Mutation("model plant: a disturbance pushes the other way", "plant", "hocbf/plant/model.py",
             "self._x = self._x + dx", "self._x = self._x - dx", PLANTS),
    Mutation("rk4: the midpoint stages at the start time", "plant", "hocbf/plant/model.py",
             "k2 = system.dynamics(x + 0.5 * dt * k1, t + 0.5 * dt, u)", "k2 = system.dynamics(x + 0.5 * dt * k1, t, u)",
             PLANTS + ("tests/test_closed_loop.py",)),
    Mutation("noise: the std not applied", "plant", "hocbf/plant/wrappers.py",
             "return y + (eps.mul_(self._scale) if eps.dtype == y.dtype else eps.to(y.dtype) * self._scale)",
             "return y + eps.to(y.dtype)", PLANTS),
    Mutation("delay: the newest measurement instead of the k-old one", "plant", "hocbf/plant/wrappers.py",
             "return self._past[0] if len(self._past) == self._past.maxlen else self._first", "return self._past[-1]",
             PLANTS),
    Mutation("delay predictor: advanced from the present time", "plant", "hocbf/plant/wrappers.py",
             "t = self.inner.t - sum(h for _, h in self._sent)", "t = self.inner.t", PLANTS),
    Mutation("delay predictor: one command short", "plant", "hocbf/plant/wrappers.py",
             "deque(maxlen=self.steps)", "deque(maxlen=max(self.steps - 1, 1))", PLANTS),
    Mutation("gradients: a run-time parameter's grad not asked for", "plant", "hocbf/safety_filter.py",
             "                or (self._has_params and self._runtime.requires_grad())):", "):",
             ("tests/test_gradients.py",)),
    Mutation("lag: Euler instead of the exact step", "plant", "hocbf/plant/wrappers.py",
             "(1.0 - math.exp(-dt / self.tau))", "min(1.0, dt / self.tau)", PLANTS),
    Mutation("mujoco: the wheel map with an extra r/L", "plant", "plugins/mujoco_unicycle.py",
             "return np.stack([self.u + 0.5 * omega, self.u - 0.5 * omega], 1)",
             "return np.stack([self.u + 0.5 * omega * self.r / self.L, self.u - 0.5 * omega * self.r / self.L], 1)",
             MUJOCO),
    Mutation("mujoco: the XML axle from r instead of L", "plant", "plugins/mujoco_unicycle.py",
             '<body name="wheel_l" pos="0 {-L / 2} 0">', '<body name="wheel_l" pos="0 {-r / 2} 0">', MUJOCO),
)


def copy_tree(dest: Path, worktree: bool = False) -> None:
    """The files the tests need, into ``dest`` (the committed tree, ``git archive HEAD``; ``worktree``: the
    working tree as it is), with ``dest/_pp/hocbf_plugins`` → ``dest/plugins``."""
    if not worktree:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", "HEAD", *COPIED], capture_output=True,
                                 check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    for name in COPIED if worktree else ():
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis"))
        elif src.exists():
            shutil.copy2(src, dest / name)
    (dest / "_pp").mkdir()
    (dest / "_pp" / "hocbf_plugins").symlink_to(dest / "plugins", target_is_directory=True)


def run_tests(copy: Path, tests: tuple[str, ...], timeout: float) -> tuple[str, float, str]:
    """``("pass" | "fail" | "timeout", seconds, the output's tail)`` of pytest on ``tests`` in ``copy``."""
    env = {**os.environ, "PYTHONPATH": f"{copy}{os.pathsep}{copy / '_pp'}", "HOCBF_CACHE_DIR": str(copy / ".kernels"),
           "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    cmd = [sys.executable, "-m", "pytest", "-n", "0", "-x", "-q", "-p", "no:cacheprovider", "--hypothesis-seed=0", *tests]
    start = time.perf_counter()
    try:
        out = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", time.perf_counter() - start, ""
    tail = (out.stdout + out.stderr).strip().splitlines()[-1:] or [""]
    return ("pass" if out.returncode == 0 else "fail"), time.perf_counter() - start, tail[0]


def check_imports(copy: Path) -> None:
    """Refuse to go on if the copy's tests would import the working tree's package instead of the copy's."""
    env = {**os.environ, "PYTHONPATH": f"{copy}{os.pathsep}{copy / '_pp'}"}
    out = subprocess.run([sys.executable, "-c", "import hocbf, hocbf_plugins; print(hocbf.__file__); "
                          "print(hocbf_plugins.__file__)"], cwd=copy, env=env, capture_output=True, text=True)
    paths = out.stdout.split()
    if out.returncode != 0 or len(paths) != 2 or not all(Path(p).resolve().is_relative_to(copy.resolve())
                                                         for p in paths):
        raise SystemExit(f"the copy does not import its own hocbf: {out.stdout}{out.stderr}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Apply plausible mutations to a copy of the tree; report survivors.")
    p.add_argument("--list", action="store_true", help="list the mutations and exit")
    p.add_argument("--only", nargs="*", default=[], help="run the mutations whose name contains one of these")
    p.add_argument("--group", nargs="*", default=[], help="run these groups only (qp, lv, jet, chain, margin, plant)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per test run (default 300)")
    p.add_argument("--keep", action="store_true", help="keep the temporary copy (its path is printed)")
    p.add_argument("--worktree", action="store_true", help="copy the working tree (default: the committed HEAD)")
    args = p.parse_args(argv)
    chosen = [m for m in MUTATIONS if (not args.only or any(s in m.name for s in args.only))
              and (not args.group or m.group in args.group)]
    if args.list:
        for m in chosen:
            print(f"{m.group:<7} {m.name}  [{m.path}; {' '.join(m.tests)}]")
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="hocbf-mutate-"))
    copy = tmp / "tree"
    copy.mkdir()
    try:
        copy_tree(copy, args.worktree)
        check_imports(copy)
        print(f"copy: {copy}; {len(chosen)} mutation(s)", flush=True)
        baseline: dict[tuple[str, ...], str] = {}
        for tests in dict.fromkeys(m.tests for m in chosen):
            state, seconds, tail = run_tests(copy, tests, args.timeout)
            baseline[tests] = state
            print(f"baseline {' '.join(tests)}: {state} ({seconds:.0f} s) {tail if state != 'pass' else ''}",
                  flush=True)
        rows = []
        for m in chosen:
            path = copy / m.path
            original = path.read_text()
            if m.old not in original:
                rows.append((m, "stale", 0.0, "the text to replace is not in the file"))
            elif baseline[m.tests] != "pass":
                rows.append((m, "baseline-fails", 0.0, "its tests fail without the mutation"))
            else:
                path.write_text(original.replace(m.old, m.new, 1))
                try:
                    state, seconds, tail = run_tests(copy, m.tests, args.timeout)
                finally:
                    path.write_text(original)
                outcome = {"fail": "killed", "timeout": "timeout", "pass": "SURVIVED"}[state]
                rows.append((m, outcome, seconds, tail if outcome != "SURVIVED" else m.note))
            m_, outcome, seconds, why = rows[-1]
            print(f"{outcome:<14} {seconds:5.0f} s  {m.group:<7} {m.name}  {why}", flush=True)
        survivors = [r for r in rows if r[1] == "SURVIVED"]
        print(f"\n{len(rows)} mutation(s): {sum(r[1] in ('killed', 'timeout') for r in rows)} killed, "
              f"{len(survivors)} survived, {sum(r[1] == 'stale' for r in rows)} stale, "
              f"{sum(r[1] == 'baseline-fails' for r in rows)} with failing baselines")
        for m, _, _, note in survivors:
            print(f"  survived: {m.name} ({m.path}; tests {' '.join(m.tests)}){' — ' + note if note else ''}")
        return 1 if survivors else 0
    finally:
        if args.keep:
            print(f"kept: {copy}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
