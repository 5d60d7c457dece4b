"""The user-style catalogue (benchmarks/catalogue.py, issue 23): every default filter takes the generated path,
its rows equal autodiff's, and its ``u`` equals an independent solve (quadprog on autodiff's rows)."""
from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from hocbf.errors import FastPathWarning
from hocbf.qp import OPTIMAL

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent / "benchmarks"))
import reference_qp  # noqa: E402
from catalogue import CATALOGUE, path_taken  # noqa: E402

#: relative to the problem's scale (``1 + |reference|``)
TOL = 1e-9


@pytest.fixture(autouse=True)
def kernel_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "kernels"))


def _relative(got: torch.Tensor, want: torch.Tensor) -> float:
    return float(((got - want).abs() / (1 + want.abs())).max()) if want.numel() else 0.0


@pytest.mark.parametrize("name", sorted(CATALOGUE))
def test_catalogue_takes_the_generated_path_and_is_exact(name):
    filt, states = CATALOGUE[name]()
    x, t = states(40, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FastPathWarning)  # a fallback fails the test, with its reason
        got = filt.filter(x, t)
    assert path_taken(filt) == "generated", path_taken(filt)
    A, b, h = filt._constraints_autodiff(x, t)
    assert _relative(got.a, A) <= TOL and _relative(got.b, b) <= TOL and _relative(got.h, h) <= TOL
    k = got.u_nominal.numpy()
    lb, ub = (np.broadcast_to(v.numpy(), k.shape) for v in filt.system.bounds(x))
    scale = 1 + np.abs(np.concatenate([k, lb, ub], 1)).max(1)
    u_ref, solved = reference_qp.solve_batch(k, A.numpy(), b.numpy(), lb, ub)
    feasible = (got.status == OPTIMAL).numpy()
    assert (feasible == solved).all()
    err = np.abs(got.u.numpy() - u_ref).max(1) / scale
    assert err[feasible].max(initial=0.0) <= 1e-8, err[feasible].max(initial=0.0)
    for i in np.flatnonzero(~feasible):  # relaxed: the least violations (quadprog's ε = 1e-6 relaxation)
        want = reference_qp.least_violations(k[i], A[i].numpy(), b[i].numpy(), lb[i], ub[i])
        norm = np.linalg.norm(A[i].numpy(), axis=1)
        have = np.maximum(b[i].numpy() - A[i].numpy() @ got.u[i].numpy(), 0.0) / np.where(norm > 0, norm, 1.0)
        assert np.abs(have - want).max() <= 1e-5 * scale[i]


def test_the_catalogue_has_the_problems_the_issue_names():
    assert len(CATALOGUE) >= 15
    for name in ("arm-linalg-solve", "acc-newtons", "planar-quadrotor", "quadrotor-3d-rotation", "bicycle",
                 "cart-pole", "mask-assignment", "logsumexp-smooth-min", "inplace-h", "inplace-f-degree-2"):
        assert name in CATALOGUE


@pytest.mark.parametrize("name", ["planar-quadrotor", "obstacle-in-box", "acc-newtons"])
def test_float32_multi_row_filters_solve_infeasible_states(name):
    """float32 states (torch's default dtype) on multi-row filters with infeasible states: no LinAlgError, float32
    out, and ``u`` near the float64 filter's (the active-set QP runs in float64 and casts back)."""
    filt, states = CATALOGUE[name]()
    x, t = states(64, seed=1)
    x = 3 * x  # many states outside the safe set: relaxed QPs
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        wide = filt.filter(x, t)
        out = filt.filter(x.float(), t.float())
    assert out.u.dtype == torch.float32 and int((out.status != OPTIMAL).sum()) > 0
    lb, ub = filt.system.bounds(x)
    scale = 1 + torch.maximum(lb.abs(), ub.abs()).max()
    assert float((out.u.double() - wide.u).abs().max()) <= 1e-3 * float(scale)
