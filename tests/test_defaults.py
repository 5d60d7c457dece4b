"""Defaults (issue 10.1, 10.5): ``solver="auto"``, ``fast="auto"``, `describe`, and given actions ``u_nominal``."""
from __future__ import annotations

import warnings

import pytest
import torch

import hocbf
from hocbf import HOCBF, ConfigError, SafetyFilter, ShapeError
from hocbf.fastpath import FastPathWarning

F64 = torch.float64


@pytest.fixture(autouse=True)
def kernel_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "kernels"))


def batch(n, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    return 2 * torch.randn(B, n, generator=g, dtype=F64), torch.rand(B, generator=g, dtype=F64)


def unicycle_parts():
    sys = hocbf.make_system("unicycle")
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5), sys, K=[1, 6])
    return sys, cbf, hocbf.make_controller("go-to-goal", system=sys, goal=(2.5, 2.5))


def two_circles():
    sys = hocbf.make_system("double-integrator")
    cbfs = [HOCBF.exponential(hocbf.make_barrier("circle", center=c, radius=0.5), sys, K=[2, 3])
            for c in ((0.5, -0.5), (-1.0, 1.0))]
    return sys, cbfs, hocbf.make_controller("go-to-goal", system=sys)


def same(got, want, tol=1e-9):
    for name in ("u", "u_nominal", "a", "b", "h", "status"):
        torch.testing.assert_close(getattr(got, name).double(), getattr(want, name).double(), atol=tol, rtol=tol,
                                   msg=name)


def test_default_filter_is_generated_fused_and_equals_autodiff():
    sys, cbf, ctrl = unicycle_parts()
    default, reference = SafetyFilter(sys, [cbf], ctrl), SafetyFilter(sys, [cbf], ctrl, fast=False)
    assert default.solver.name == "closed-form" and default.fast == "auto"
    assert "not set up yet" in repr(default)  # nothing traced in __init__
    for B in (1, 50, 1, 1):  # the first call sets up the generated code, every call runs it
        x, t = batch(3, B, seed=B)
        same(default.filter(x, t), reference.filter(x, t))
    assert default._step is not None and default._step.active
    text = default._step.describe()
    assert "rows: generated" in text and "QP: fused" in text and text in repr(default)
    assert "rows: autodiff" in reference.describe() and "fast=False" in reference.describe()


def test_auto_chooses_the_engine_on_the_first_call_and_describe_names_it():
    from hocbf.fastpath.result import FusedResult

    sys, cbf, ctrl = unicycle_parts()
    x, t = batch(3, 5, seed=7)
    filt = SafetyFilter(sys, [cbf], ctrl)
    first = filt.filter(x, t)
    assert isinstance(first, FusedResult) and filt._step.traces == 1  # traced, validated, built and run: call 1
    same(first, SafetyFilter(sys, [cbf], ctrl, fast=False).filter(x, t))  # to the validation tolerance
    text = filt.describe()
    assert "rows: generated" in text and "QP: fused" in text
    told = SafetyFilter(sys, [cbf], ctrl)
    assert told.describe() == text  # named before any call: the engine the first call then runs
    same(told.filter(x, t), first, tol=0)
    assert filt._step.traces == told._step.traces == 1


def test_several_rows_default_to_active_set_with_generated_rows():
    sys, cbfs, ctrl = two_circles()
    default = SafetyFilter(sys, cbfs, ctrl)
    assert default.solver.name == "active-set" and "2 constraint rows" in default.solver_reason
    x, t = batch(4, 30, seed=3)
    want = SafetyFilter(sys, cbfs, ctrl, solver="daqp", fast=False).filter(x, t)
    autodiff = SafetyFilter(sys, cbfs, ctrl, fast=False).filter(x, t)
    first = default.filter(x, t)  # whichever engine the first call runs
    same(first, autodiff)
    step = default.compiled()  # the generated step that describe() names: compared itself, not its fallback
    assert step is not None and step.active and step._compiled.c is not None
    got = step.run(x, t)
    assert got is not None
    torch.testing.assert_close(got.u, want.u, atol=1e-6, rtol=1e-6)  # daqp is exact to its tolerance only
    same(got, autodiff)
    text = default.describe()
    assert "rows: generated" in text and "backend 'active-set'" in text and "solver='auto'" in text


def test_closed_form_with_several_rows_names_the_way_out():
    """The row limit is checked once, when the filter is built (whatever engine would run it)."""
    sys, cbfs, ctrl = two_circles()
    for fast in (False, "auto", True):
        with pytest.raises(ConfigError, match="at most 1") as err:
            SafetyFilter(sys, cbfs, ctrl, solver="closed-form", fast=fast)
        assert "solver='auto'" in str(err.value) and "'active-set'" in str(err.value)


def test_policy_with_a_solver_instance_is_applied_or_refused():
    sys, cbf, ctrl = unicycle_parts()
    slack = hocbf.make_solver("closed-form")
    with pytest.raises(ConfigError, match="policy='raise'.*make_solver"):
        SafetyFilter(sys, [cbf], ctrl, solver=slack, policy="raise")
    strict = hocbf.make_solver("closed-form", policy="raise")
    assert SafetyFilter(sys, [cbf], ctrl, solver=strict, policy="raise").solver is strict
    assert SafetyFilter(sys, [cbf], ctrl, solver="daqp", policy="raise").solver.policy == "raise"


def test_bad_fast_value():
    sys, cbf, ctrl = unicycle_parts()
    with pytest.raises(ConfigError, match="fast must be 'auto', True or False"):
        SafetyFilter(sys, [cbf], ctrl, fast="yes")


def test_auto_falls_back_with_one_warning_that_says_why():
    class Special(hocbf.Barrier):
        def h(self, x, t):  # lgamma has no scalar rule (nor a decomposition)
            return x[:, 0] ** 2 + x[:, 1] ** 2 - 1 + 0.01 * torch.lgamma(2 + x[:, 0] ** 2)

    sys, _, ctrl = unicycle_parts()
    cbf = HOCBF.exponential(Special(), sys, K=[1, 6])
    filt, reference = SafetyFilter(sys, [cbf], ctrl), SafetyFilter(sys, [cbf], ctrl, fast=False)
    x, t = batch(3, 8)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        for _ in range(5):
            same(filt.filter(x, t), reference.filter(x, t), tol=0)
    fast_warnings = [w for w in seen if issubclass(w.category, FastPathWarning)]
    assert len(fast_warnings) == 1 and "lgamma" in str(fast_warnings[0].message)
    assert "rows: autodiff" in filt.describe() and "lgamma" in filt.describe()


@pytest.mark.parametrize("fast", [False, "auto"])
def test_given_actions_are_filtered_without_a_controller(fast):
    sys, cbf, ctrl = unicycle_parts()
    x, t = batch(3, 40, seed=5)
    u_policy = torch.randn(40, 1, generator=torch.Generator().manual_seed(1), dtype=F64)

    class Replay(hocbf.Controller):  # the same actions, through a controller
        name = "replay"

        def __call__(self, x, t):
            return u_policy

    want = SafetyFilter(sys, [cbf], Replay(), fast=False).filter(x, t)
    bare, with_ctrl = SafetyFilter(sys, [cbf], fast=fast), SafetyFilter(sys, [cbf], ctrl, fast=fast)
    for _ in range(2):  # under "auto", the first call sets up the generated code, every call runs it
        same(bare.filter(x, t, u_nominal=u_policy), want)
        torch.testing.assert_close(bare(x, t, u_nominal=u_policy), want.u, atol=1e-9, rtol=1e-9)
        same(with_ctrl.filter(x, t, u_nominal=u_policy), want)  # with a controller, u_nominal replaces it
    assert not torch.allclose(want.u, SafetyFilter(sys, [cbf], ctrl, fast=False)(x, t))  # it did replace it
    if fast == "auto":
        assert bare._step.active and "nominal input k given" in bare.describe()
        assert with_ctrl._step._kernels[True].torch_controller  # the kernel with k as an input ran


@pytest.mark.parametrize("fast", [False, "auto"])
def test_given_actions_of_the_wrong_shape_or_missing(fast):
    sys, cbf, _ = unicycle_parts()
    filt = SafetyFilter(sys, [cbf], fast=fast)
    x, t = batch(3, 4)
    with pytest.raises(ShapeError, match=r"u_nominal has shape \(4, 2\), expected \(4, 1\)"):
        filt.filter(x, t, u_nominal=torch.zeros(4, 2, dtype=F64))
    with pytest.raises(ShapeError, match=r"u_nominal has shape \(4,\)"):
        filt(x, t, u_nominal=torch.zeros(4, dtype=F64))
    with pytest.raises(ConfigError, match="no controller: pass u_nominal"):
        filt.filter(x, t)
