"""Targets by numerical differentiation: exact on polynomials, the ZOH pairing, and the error on real rollouts."""
from __future__ import annotations

import math
from inspect import signature

import numpy as np
import pytest
import torch

import hocbf
from hocbf import HOCBF, BoxGoal, ConfigError, SafetyFilter, simulate
from hocbf.learning import Differentiator, ExplorationNoise, differentiate

FAST = {"fast": True} if "fast" in signature(SafetyFilter).parameters else {}
METHODS = [Differentiator(), Differentiator(step=2), Differentiator("savgol"),
           Differentiator("savgol", window=3, degree=4)]


@pytest.mark.parametrize("diff", METHODS, ids=repr)
@pytest.mark.parametrize("r", [1, 2, 3])
def test_exact_on_polynomials_with_nonuniform_times(diff, r):
    """A polynomial of degree <= r (u = 0) is differentiated exactly, also on a jittered time grid."""
    rng = np.random.default_rng(0)
    times = np.cumsum(0.2 + 0.05 * rng.random((2, 60)), axis=1)
    coef = [0.3, -1.2, 0.7, 0.25][: r + 1]
    h = sum(c * times**k for k, c in enumerate(coef))
    out = differentiate(h, times, np.zeros((2, 59, 1)), np.array([59, 40]), r, diff)
    t = times[out.state, out.step]
    for m in range(1, r + 1):
        exact = sum(c * math.perm(k, m) * t ** (k - m) for k, c in enumerate(coef) if k >= m)
        np.testing.assert_allclose(out.derivs[:, m - 1], exact, rtol=1e-7, atol=1e-7)
    assert out.step[out.state == 1].max() <= 40 - diff.reach(r)  # only the active part of state 1


def test_central_pairing_weights():
    """Second central difference: h'' pairs with (u_{k-1} + u_k)/2 and h' picks up dt/4·(u_k − u_{k-1})."""
    dt, rng = 0.2, np.random.default_rng(1)
    u = rng.normal(size=(1, 10, 2))
    out = differentiate(rng.normal(size=(1, 11)), dt * np.arange(11), u, np.array([10]), 2)
    k = out.step
    np.testing.assert_allclose(out.u, (u[0, k - 1] + u[0, k]) / 2, atol=1e-12)
    np.testing.assert_allclose(out.u_lower[:, 0], dt / 4 * (u[0, k] - u[0, k - 1]), atol=1e-12)


def test_step_must_be_positive_integer():
    with pytest.raises(ConfigError, match="step"):
        Differentiator(step=0)
    with pytest.raises(ConfigError, match="method"):
        Differentiator("spline")


def _exp3_rollout(n=10, steps=400):
    nominal = hocbf.make_system("unicycle")
    real = nominal.with_params(u=0.7)
    bar = hocbf.make_barrier("moving-circle", center=(-2, 0), velocity=(0.06, 0), radius=0.5)
    cbf = HOCBF.exponential(bar, nominal, K=[1, 6])
    ctrl = ExplorationNoise(hocbf.make_controller("go-to-goal", system=nominal, goal=(2.5, 2.5)), 0.3,
                            torch.Generator().manual_seed(1))
    gen = torch.Generator().manual_seed(0)
    p = -2.5 + torch.rand(n, 2, generator=gen, dtype=torch.float64)
    x0 = torch.cat([p, torch.atan2(2.5 - p[:, 1:], 2.5 - p[:, :1])], 1)
    filt = SafetyFilter(nominal, [cbf], ctrl, solver="closed-form", **FAST)
    with torch.no_grad():
        traj = simulate(real, filt, x0, 0.2, steps, goal=BoxGoal((2.5, 2.5), 0.25), stop_on_goal=True,
                        check_start=False)
    return traj, HOCBF.exponential(bar, real, K=[1, 6])


def _target_errors(traj, oracle, diff):
    out = differentiate(traj.h[..., 0].numpy(), traj.t.numpy(), traj.u.numpy(), traj.steps.numpy(), 2, diff)
    x, t = traj.x[out.state, out.step], traj.t[out.step]
    jet = oracle.jet(x, t)
    u_paired, u_k = torch.as_tensor(out.u), traj.u[out.state, out.step]
    e1 = out.derivs[:, 0] - (jet.gain.numpy() * out.u_lower[:, 0]).sum(-1) - jet.values[:, 1].numpy()
    e2 = out.derivs[:, 1] - jet.top(u_paired).numpy()
    e2_unpaired = out.derivs[:, 1] - jet.top(u_k).numpy()
    e1_unpaired = out.derivs[:, 0] - jet.values[:, 1].numpy()
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    return rms(e1), rms(e2), rms(e1_unpaired), rms(e2_unpaired)


def test_target_error_against_the_exact_derivatives():
    """Measured on experiment 3's real unicycle (dt = 0.2, exploration noise 0.3): central differences give
    RMSE 1.8e-4 (h') and 1.3e-3 (h'', paired with the mean control); unpaired, 1.8e-3 and 1.8e-2."""
    traj, oracle = _exp3_rollout()
    e1, e2, e1_raw, e2_raw = _target_errors(traj, oracle, Differentiator())
    assert e1 < 4e-4 and e2 < 2.5e-3
    assert e1_raw > 5 * e1 and e2_raw > 5 * e2  # the pairing is what makes them small
    for diff in METHODS[1:]:  # wider stencils: still bounded, a little worse at this dt
        e1, e2, _, _ = _target_errors(traj, oracle, diff)
        assert e1 < 1e-3 and e2 < 3e-3, diff
