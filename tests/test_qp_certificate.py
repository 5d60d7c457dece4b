"""The QP optimality certificate (hocbf.fastpath.certificate): it accepts every exact solution and rejects
perturbed ones, in units from 1e-6 to 1e6; validation takes the fused QP by it, not by a reference solver."""
from __future__ import annotations

import numpy as np
import pytest
from reference_qp import slack_solve, solve

from hocbf.fastpath import dense_qp
from hocbf.fastpath.certificate import CERTIFICATE_TOL, nnls, residual_one
from hocbf.qp import OPTIMAL

SCALES = (1e-6, 1e-3, 1.0, 1e3, 1e6)


def _problem(rng: np.random.Generator, c: float):
    """A QP in units ``c`` of ``u`` with rows of magnitudes 1e-3..1e3 (feasible or not)."""
    m, q = int(rng.integers(1, 5)), int(rng.integers(1, 7))
    A = rng.normal(size=(q, m)) * 10.0 ** rng.uniform(-3, 3, size=(q, 1))
    u0 = c * rng.normal(size=m)
    b = A @ u0 + c * np.abs(A).sum(1) * rng.uniform(-1.0, 1.5, size=q)
    k = c * rng.normal(size=m) * 2
    lb, ub = np.full(m, -3.0 * c), np.full(m, 3.0 * c)
    return k, A, b, lb, ub


def _least_violation(k, A, b, lb, ub) -> np.ndarray:
    """The C dense QP's least-violation ``u`` (QR updates; the torch backends' ε-regularized stage 1 is off by
    up to 5e-8 of the scale at 1e-3 units, which the certificate rejects)."""
    u, status, _ = dense_qp.solve(k[None], A[None], b[None], lb[None], ub[None])
    return u[0], int(status[0]) != OPTIMAL


def _exact(k, A, b, lb, ub):
    u = solve(k, A, b, lb, ub)
    return (u, False) if u is not None else _least_violation(k, A, b, lb, ub)


@pytest.mark.parametrize("c", SCALES)
def test_accepts_exact_and_rejects_perturbed_solutions(c):
    rng = np.random.default_rng(int(np.log10(c)) + 10)
    kinds = set()
    for _ in range(40):
        k, A, b, lb, ub = _problem(rng, c)
        u, relaxed = _exact(k, A, b, lb, ub)
        kinds.add(relaxed)
        assert residual_one(k, A, b, lb, ub, u, relaxed) <= CERTIFICATE_TOL
        for _ in range(3):  # any direction, 1e-6 of the problem's scale
            d = rng.normal(size=len(u))
            bad = u + 1e-6 * c * d / np.abs(d).max()
            assert residual_one(k, A, b, lb, ub, bad, relaxed) > CERTIFICATE_TOL
    assert kinds == {False, True}  # both hard and relaxed states were certified


@pytest.mark.parametrize("c", SCALES)
def test_slack_policy_certificate(c):
    rng = np.random.default_rng(3)
    for _ in range(20):
        k, A, b, lb, ub = _problem(rng, c)
        u = slack_solve(k, A, b, lb, ub, rho=1e3)
        assert residual_one(k, A, b, lb, ub, u, True, rho=1e3) <= 1e-8
        assert residual_one(k, A, b, lb, ub, u + 1e-5 * c, True, rho=1e3) > 1e-8


def _catalogue(name):
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent.parent / "benchmarks"))
    from catalogue import CATALOGUE, path_taken
    return CATALOGUE[name](), path_taken


@pytest.fixture(autouse=True)
def kernel_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "kernels"))


def test_a_worse_reference_does_not_refuse_the_fused_qp(monkeypatch):
    """The torch backend returns a u off by 1e-7 of its scale: validation does not compare with it."""
    (filt, states), path_taken = _catalogue("obstacle-in-box")
    call = type(filt.solver).__call__

    def worse(self, problem):
        result = call(self, problem)
        result.u = result.u * (1 + 1e-7)
        return result

    monkeypatch.setattr(type(filt.solver), "__call__", worse)
    x, t = states(8)
    filt.filter(x, t)
    assert path_taken(filt) == "generated", path_taken(filt)


def test_a_fused_qp_off_its_optimum_is_refused(monkeypatch):
    """A kernel whose u is off by 1e-7 of the problem's scale fails its certificate: autodiff runs, and the
    warning says by how much."""
    from hocbf.errors import FastPathWarning
    from hocbf.fastpath import filter as fast_filter

    (filt, states), path_taken = _catalogue("obstacle-in-box")
    execute = fast_filter.FastFilter._execute

    def off(self, kernel, x, t, extra):
        out = execute(self, kernel, x, t, extra)
        o, m = kernel.offsets["u"], kernel.spec.m
        out[:, o:o + m] *= 1 + 1e-7
        return out

    monkeypatch.setattr(fast_filter.FastFilter, "_execute", off)
    x, t = states(8)
    with pytest.warns(FastPathWarning, match="optimality certificate"):
        filt.filter(x, t)
    assert path_taken(filt).startswith("autodiff")


@pytest.mark.parametrize("seed", range(3))
def test_nnls_reaches_scipys_least_residual(seed):
    """The certificate's own NNLS (it spares the import of scipy.optimize) against scipy's, on small problems in
    units 1e-6..1e6, with duplicate and zero columns and zero right-hand sides."""
    from scipy.optimize import nnls as scipy_nnls

    rng = np.random.default_rng(seed)
    for _ in range(500):
        m, a = int(rng.integers(1, 8)), int(rng.integers(1, 12))
        M = rng.normal(size=(m, a)) * 10.0 ** rng.uniform(-6, 6)
        if rng.random() < 0.3:
            M[:, rng.integers(0, a)] = M[:, 0]
        if rng.random() < 0.2:
            M[:, rng.integers(0, a)] = 0.0
        d = rng.normal(size=m) * 10.0 ** rng.uniform(-6, 6) * (rng.random() > 0.1)
        nu = nnls(M, d)
        assert (nu >= 0).all()
        best = np.linalg.norm(M @ scipy_nnls(M, d)[0] - d)
        assert np.linalg.norm(M @ nu - d) <= best + 1e-11 * np.linalg.norm(d)
