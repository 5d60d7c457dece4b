"""The calibrated margin: conformal quantiles, and experiment 3 (moving obstacle, real u = 0.7) end to end."""
from __future__ import annotations

from inspect import signature

import pytest
import torch

import hocbf
from hocbf import HOCBF, BoxGoal, ConfigError, SafetyFilter, simulate
from hocbf.learning import TrainConfig, calibrate_margin, conformal_quantile, train_residuals

FAST = {"fast": True} if "fast" in signature(SafetyFilter).parameters else {}
#: about 11 s with the generated-code filter, several times that on the autodiff one
slow_without_fast = (lambda f: f) if FAST else pytest.mark.slow


def test_conformal_quantile_is_the_finite_sample_rank():
    scores = torch.arange(1.0, 20.0)  # 19 scores: ⌈20·0.9⌉ = 18th smallest
    assert conformal_quantile(scores, 0.9) == 18.0
    assert conformal_quantile(scores, 0.99) == 19.0  # beyond the data: the largest
    with pytest.raises(ConfigError, match="quantile"):
        conformal_quantile(scores, 1.0)


def _scene():
    nominal = hocbf.make_system("unicycle")
    bar = hocbf.make_barrier("moving-circle", center=(-2, 0), velocity=(0.06, 0), radius=0.5)
    cbf = HOCBF.exponential(bar, nominal, K=[1, 6])
    ctrl = hocbf.make_controller("go-to-goal", system=nominal, goal=(2.5, 2.5))
    return nominal, nominal.with_params(u=0.7), bar, cbf, SafetyFilter(nominal, [cbf], ctrl, **FAST)


def test_margin_is_the_error_quantile_near_the_boundary():
    """With no residual the error is the nominal model's: ψ_2 of a constant offset d in h'' is d."""
    nominal, real, bar, cbf, filt = _scene()
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(400, 3, generator=gen, dtype=torch.float64)
    t = torch.rand(400, generator=gen, dtype=torch.float64)
    u = torch.randn(400, 1, generator=gen, dtype=torch.float64)
    jet = cbf.jet(x, t)
    offset = torch.linspace(0.0, 0.1, 400, dtype=torch.float64)  # the nominal h'' overestimates by this much
    rows = {"x": x, "t": t, "u": u, "h": jet.values[:, 0], "trajectory": torch.arange(400) % 20,
            "targets": torch.stack([jet.values[:, 1], jet.top(u) - offset], 1)}
    eps_row = calibrate_margin(cbf, None, rows, quantile=0.9, near=1.0, scope="row")
    assert eps_row == pytest.approx(float(torch.sort(offset).values[360]), abs=1e-12)  # ⌈401·0.9⌉ = 361st
    eps_traj = calibrate_margin(cbf, None, rows, quantile=0.9, near=1.0)
    assert eps_traj == pytest.approx(float(offset[torch.arange(400) % 20 == 18].max()), abs=1e-12)
    near = calibrate_margin(cbf, None, rows, quantile=0.9, near=0.1, scope="row")
    idx = torch.argsort(rows["h"].abs())[:40]
    assert near == pytest.approx(float(torch.sort(offset[idx]).values[36]), abs=1e-12)


def _starts(n: int, gen: torch.Generator) -> torch.Tensor:
    p = -2.5 + torch.rand(n, 2, generator=gen, dtype=torch.float64)
    th = torch.atan2(2.5 - p[:, 1], 2.5 - p[:, 0]) + 0.1 * torch.randn(n, generator=gen, dtype=torch.float64)
    return torch.cat([p, th[:, None]], 1)


@slow_without_fast
def test_experiment3_learned_with_margin_is_strictly_safe():
    """The paper's configuration; 50 seeded starts: strict h >= 0 on >= 96% with the margin.

    Measured over training seeds 0-5: 100% with the margin (ε = 0.009-0.022), 34% without it
    (100% at tolerance 0.01); the nominal filter 10%, the top order only without margin 12%.
    """
    nominal, real, bar, cbf, filt = _scene()
    goal = BoxGoal((2.5, 2.5), 0.25)
    result = train_residuals(real, filt, _starts, TrainConfig(seed=0), goal=goal)
    x0 = _starts(50, torch.Generator().manual_seed(2024))
    rates = {}
    for name, residual in [("margin", result.residuals[0]), ("nomargin", result.residuals[0].without_margin())]:
        with torch.no_grad():
            traj = simulate(real, filt.with_residuals([residual]), x0, 0.2, 1000, goal=goal, stop_on_goal=True,
                            check_start=False)
        rates[name] = (traj.safe_rate, float(traj.safe_within(0.01).double().mean()))
    assert result.margins[0] > 0
    assert rates["margin"][0] >= 0.96, rates
    assert rates["nomargin"][1] >= 0.9, rates  # without the margin it grazes: safe at tolerance, not strictly
