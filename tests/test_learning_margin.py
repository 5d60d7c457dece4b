"""The calibrated margin: conformal quantiles, and experiment 3 (moving obstacle, real u = 0.7) end to end."""
from __future__ import annotations

import math
import warnings
from inspect import signature

import pytest
import torch

import hocbf
from hocbf import HOCBF, BoxGoal, ConfigError, SafetyFilter, simulate
from hocbf.learning import TrainConfig, calibrate_margin, conformal_quantile, train_residuals
from hocbf.learning.margin import CoverageWarning, conformal_rank, margin_calibration, scores_needed

FAST = {"fast": True} if "fast" in signature(SafetyFilter).parameters else {}
#: about 11 s with the generated-code filter, several times that on the autodiff one
slow_without_fast = (lambda f: f) if FAST else pytest.mark.slow


def test_conformal_quantile_is_the_finite_sample_rank():
    scores = torch.arange(1.0, 20.0)  # 19 scores: ⌈20·0.9⌉ = 18th smallest
    assert conformal_quantile(scores, 0.9) == 18.0
    with pytest.warns(CoverageWarning, match="19 held-out score.*needs 99.*probability 0.95 only"):
        assert conformal_quantile(scores, 0.99) == 19.0  # beyond the data: the largest, with a warning
    with pytest.raises(ConfigError, match="quantile"):
        conformal_quantile(scores, 1.0)


@pytest.mark.parametrize("n", [1, 3, 10, 18, 19, 100])
def test_measured_coverage_is_the_reported_achieved_level(n):
    """Exchangeable synthetic scores: P(new score <= the margin) is the reported level, and >= q once n >= 19.

    The issue measured 0.51, 0.75, 0.91 at n = 1, 3, 10 for q = 0.95 with no warning; the achieved levels
    are n/(n+1) there, and 96/101 = 0.9505 at n = 100.
    """
    q, trials = 0.95, 4000
    gen = torch.Generator().manual_seed(n)
    scores = torch.rand(trials, n + 1, generator=gen, dtype=torch.float64)
    short = n < scores_needed(q)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        eps = torch.tensor([conformal_quantile(s[:n], q) for s in scores])
    assert bool(caught) == short and all(issubclass(w.category, CoverageWarning) for w in caught)
    covered = float((scores[:, n] <= eps).double().mean())
    rank, achieved = conformal_rank(n, q)
    assert achieved == pytest.approx(min(n, math.ceil((n + 1) * q)) / (n + 1))
    assert abs(covered - achieved) < 4 * math.sqrt(achieved * (1 - achieved) / trials) + 1e-9, (covered, achieved)
    assert (achieved < q) == short
    if short:
        with pytest.raises(ConfigError, match="too few.*margin_policy = 'raise'"):
            conformal_quantile(scores[0, :n], q, policy="raise")


def test_scores_needed_is_the_first_n_with_full_coverage():
    for q in (0.5, 0.8, 0.9, 0.95, 0.99, 0.999):
        n = scores_needed(q)
        assert conformal_rank(n, q)[1] >= q
        assert n == 1 or conformal_rank(n - 1, q)[1] < q
    assert scores_needed(0.95) == 19 and scores_needed(0.9) == 9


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
    cal = margin_calibration(cbf, None, rows, quantile=0.9, near=1.0)
    assert (cal.n, cal.rows, cal.rank, cal.scope) == (20, 400, 19, "trajectory")  # ⌈21·0.9⌉ = 19 of 20
    assert cal.achieved == pytest.approx(19 / 21) and cal.nominal == 0.9 and not cal.short
    # the empirical coverage: the held-out rows whose error passes ε (offset 398/3990 is ε: only the last row)
    assert cal.heldout == 400 and cal.exceeded == pytest.approx(1 / 400, abs=1e-12)
    by_row = margin_calibration(cbf, None, rows, quantile=0.9, near=1.0, scope="row")
    assert by_row.exceeded == pytest.approx(39 / 400, abs=1e-12)  # rows 361 … 399 lie above the 361st smallest
    with pytest.warns(CoverageWarning, match="moving-circle.*20 held-out"):
        short = margin_calibration(cbf, None, rows, quantile=0.97, near=1.0)
    assert short.achieved == pytest.approx(20 / 21) and short.short and short.margin == pytest.approx(0.1)
    with pytest.raises(ConfigError, match="moving-circle"):
        margin_calibration(cbf, None, rows, quantile=0.97, near=1.0, policy="raise")


def _starts(n: int, gen: torch.Generator) -> torch.Tensor:
    p = -2.5 + torch.rand(n, 2, generator=gen, dtype=torch.float64)
    th = torch.atan2(2.5 - p[:, 1], 2.5 - p[:, 0]) + 0.1 * torch.randn(n, generator=gen, dtype=torch.float64)
    return torch.cat([p, th[:, None]], 1)


@pytest.mark.slow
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
    cov = result.coverage[0]  # 20 calibration rollouts under the final filter: each one is a score
    assert (cov["n"], cov["nominal"], cov["scope"]) == (20, 0.95, "trajectory")
    assert cov["achieved"] == pytest.approx(20 / 21) and cov["margin"] == result.margins[0]
    assert cov["kappa"] > 0  # the ensemble's margin: κ·s(x)
    assert result.residuals[0].margin_calibration == cov
    assert rates["margin"][0] >= 0.96, rates
    assert rates["nomargin"][1] >= 0.9, rates  # without the margin it grazes: safe at tolerance, not strictly
