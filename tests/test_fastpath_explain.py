"""hocbf.explain, one FastPathWarning per filter with the op and the fix, the cached verdict of a failing trace,
and describe() of a QP left to a per-state backend."""
from __future__ import annotations

import warnings

import pytest
import torch

import hocbf
from hocbf import HOCBF, Barrier, SafetyFilter
from hocbf.errors import FastPathWarning
from hocbf.fastpath import filter as fast_filter


@pytest.fixture(autouse=True)
def kernel_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "kernels"))


class Erf(Barrier):
    """``erfinv`` has no scalar rule and no decomposition: the fast path cannot take it."""

    def h(self, x, t):
        return 1.5 - torch.special.erfinv(torch.tanh(x[:, 0] ** 2 + x[:, 1] ** 2) * 0.5)


def _filter(barrier=None):
    system = hocbf.make_system("unicycle")
    barrier = barrier or Erf()
    ctrl = hocbf.make_controller("go-to-goal", system=system, goal=(2.5, 2.5))
    return SafetyFilter(system, [HOCBF.exponential(barrier, system, K=[1.0, 6.0])], ctrl)


def _states(n=4):
    x = torch.tensor([[-2.0, -2.0, 0.3]], dtype=torch.float64).repeat(n, 1) + 0.01 * torch.arange(n)[:, None]
    return x, torch.zeros(n, dtype=torch.float64)


def test_one_warning_per_filter_that_names_the_op_and_the_fix():
    filt = _filter()
    x, t = _states()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(3):
            filt.filter(x, t)
            filt.filter(x, t, u_nominal=torch.zeros(len(x), 1, dtype=torch.float64))  # the other kernel
    fast = [w for w in caught if issubclass(w.category, FastPathWarning)]
    assert len(fast) == 1
    assert "erf_inv" in str(fast[0].message) and "elementary torch ops" in str(fast[0].message)


def test_a_failing_trace_is_not_repeated_by_a_new_filter(monkeypatch):
    _filter().filter(*_states())  # fails once (the verdict is kept)
    calls = []
    build = fast_filter.build_kernel
    monkeypatch.setattr(fast_filter, "build_kernel", lambda *a, **k: calls.append(1) or build(*a, **k))
    with pytest.warns(FastPathWarning, match="erf_inv"):
        _filter().filter(*_states())
    assert calls == []
    other = _filter(hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5))  # other components trace
    other.filter(*_states())
    assert calls and other.describe().startswith("rows: generated")


def test_explain_lists_every_op_and_its_coverage():
    text = hocbf.explain(_filter())
    assert "aten.erfinv.default: covered (decomposed" in text  # into prims.erf_inv, which has no rule:
    assert "fast path off: the fast path has no scalar rule for prims.erf_inv" in text  # the verdict says so
    assert "aten.sin.default: covered" in text or "aten.cos.default: covered" in text
    assert "what runs: rows: autodiff" in text


def test_explain_marks_linear_algebra_as_covered_by_formulas():
    class Solve(Barrier):
        def h(self, x, t):
            M = torch.stack([torch.stack([2 + x[:, 0] ** 2, x[:, 1]], -1), torch.stack([x[:, 1], 3 + 0 * x[:, 0]], -1)], -2)
            return torch.linalg.solve(M, x[:, :2]).sum(-1) + 2.0

    text = hocbf.explain(_filter(Solve()))
    assert "_linalg_solve_ex.default: covered (formula)" in text


def test_describe_says_a_numpy_backend_runs_once_per_state():
    filt = _filter(hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5))
    filt = SafetyFilter(filt.system, filt.cbfs, filt.controller, solver="daqp", fast=True)
    filt.step_qp = None
    step = fast_filter.FastFilter(filt, qp="solver")
    assert "called once per state from a Python loop" in step.describe()
