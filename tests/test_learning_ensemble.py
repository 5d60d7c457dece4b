"""The ensemble residual: its spread, the locally adaptive conformal margin, the fallback and the trust checks."""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch

import hocbf
from hocbf import HOCBF
from hocbf.errors import ConfigError
from hocbf.learning import MLPResidual, TrainConfig, load_residuals, save_residuals
from hocbf.learning.ensemble import FADE, EnsembleNet, chain_weights, spread
from hocbf.learning.margin import margin_calibration
from hocbf.learning.trust import LearningWarning, model_checks, model_findings, rollout_findings, summary, warn
from hocbf.residual import Remainder, ResidualModel

F64 = torch.float64


class Integrator(hocbf.System):
    """x' = u (one state, one input)."""

    state_dim, control_dim = 1, 1

    def f(self, x, t):
        return torch.zeros_like(x)

    def g(self, x, t):
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype)


class Position(hocbf.Barrier):
    """h = x + 5 (relative degree 1)."""

    def h(self, x, t):
        return x[:, 0] + 5.0


class KnownSpread(ResidualModel):
    """A zero remainder whose "ensemble" spread is the known noise scale ``0.1 + x²``."""

    members = 5

    def __init__(self) -> None:
        super().__init__(1, 1)
        self.register_buffer("trust_level", torch.tensor(1e9, dtype=F64))

    def uncertainty(self, x, t, history=None):
        return 0.1 + x[:, 0] ** 2

    def forward(self, x, t, history=None):
        return Remainder(torch.zeros(x.shape[0], 1, dtype=x.dtype), torch.zeros(x.shape[0], 1, dtype=x.dtype))


def _rows(gen: torch.Generator, runs: int, length: int = 30) -> dict[str, torch.Tensor]:
    """Held-out rows whose measured ``h'`` errs by ``(0.1 + x²)·N(0, 1)``: heteroscedastic noise."""
    x = 2 * torch.rand(runs * length, 1, generator=gen, dtype=F64) - 1
    u = torch.randn(runs * length, 1, generator=gen, dtype=F64)
    noise = (0.1 + x[:, 0] ** 2) * torch.randn(runs * length, generator=gen, dtype=F64)
    return {"x": x, "t": torch.zeros(len(x), dtype=F64), "u": u, "h": x[:, 0] + 5.0,
            "targets": (u[:, 0] - noise)[:, None], "trajectory": torch.arange(runs).repeat_interleave(length)}


def test_locally_adaptive_margin_covers_a_new_run_at_the_stated_level():
    cbf = HOCBF.exponential(Position(), Integrator(), K=[1.0])
    model, gen = KnownSpread(), torch.Generator().manual_seed(0)
    covered, trials, kappas = 0, 300, []
    for _ in range(trials):
        cal = margin_calibration(cbf, model, _rows(gen, 20), quantile=0.9, near=1.0)
        test = _rows(gen, 1)
        err = -(test["targets"][:, 0] - test["u"][:, 0])  # learned (zero remainder) minus measured
        covered += bool((err <= cal.kappa * model.uncertainty(test["x"], test["t"])).all())
        kappas.append(cal.kappa)
    assert cal.achieved >= 0.9
    rate, se = covered / trials, math.sqrt(0.9 * 0.1 / trials)
    assert rate >= 0.9 - 3 * se, rate
    assert rate <= 0.99  # not a margin so wide that it always covers
    # the margin adapts: κ·s(x) is 11x wider at |x| = 1 than at x = 0, a constant margin would not be
    assert np.median(kappas) * 0.1 < cal.margin < np.median(kappas) * 1.1


def test_ensemble_spread_is_high_in_a_hole_of_the_data_and_low_on_it():
    torch.manual_seed(0)
    x = torch.cat([torch.linspace(-3, -1.2, 60), torch.linspace(1.2, 3, 60)])[:, None].double()
    y = torch.sin(2 * x)
    net = EnsembleNet(5, [1, 32, 32, 1], torch.nn.Tanh, F64)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(600):
        opt.zero_grad()
        ((net(x) - y) ** 2).mean().backward()
        opt.step()
    with torch.no_grad():
        def s(points):
            out = net(torch.tensor(points, dtype=F64)[:, None])
            return spread(out, torch.zeros(5, len(points), 1, dtype=F64), torch.ones(1, dtype=F64),
                          torch.ones(1, dtype=F64))
        on, hole, far = s([-2.5, -1.5, 1.5, 2.5]), s([-0.3, 0.0, 0.3]), s([6.0, -6.0])
    assert float(hole.min()) > 3 * float(on.max()), (on, hole)
    assert float(far.min()) > 3 * float(on.max()), (on, far)


def test_the_ensemble_falls_back_to_the_nominal_row_with_the_widest_margin_off_its_data():
    nominal = hocbf.make_system("unicycle")
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), nominal, K=[1, 6])
    model = MLPResidual.for_hocbf(cbf, hidden=(16,), members=4, dtype="float64")
    assert torch.allclose(model.chain_weights, torch.tensor([6.0, 1.0], dtype=F64))  # k_1 for h', 1 for h''
    x = torch.randn(64, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    t = torch.zeros(64, dtype=F64)
    s = model.uncertainty(x, t)
    with torch.no_grad():
        model.kappa.fill_(2.0)
        model.trust_level.fill_(float(s.median()))
    rem = model(x, t)
    inside, off = s <= model.trust_level, s >= FADE * model.trust_level
    assert inside.any() and off.any()
    full_d, full_s = (v.mean(0) for v in model.member_remainders(x, t))
    torch.testing.assert_close(rem.delta[inside], full_d[inside])
    torch.testing.assert_close(rem.sigma[inside], full_s[inside])
    assert bool((rem.delta[off] == 0).all()) and bool((rem.sigma[off] == 0).all())
    torch.testing.assert_close(rem.margin[inside], 2.0 * s[inside])
    torch.testing.assert_close(rem.margin[off], torch.full_like(s[off], 2.0 * FADE * float(model.trust_level)))
    assert model.without_margin()(x, t).margin is None


def test_chain_weights_are_the_ecbf_gains():
    nominal = hocbf.make_system("unicycle")
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), nominal, K=[2.0, 3.0])
    torch.testing.assert_close(chain_weights(cbf, [0, 1]), torch.tensor([3.0, 1.0], dtype=F64))
    torch.testing.assert_close(chain_weights(cbf, [1]), torch.tensor([1.0], dtype=F64))


class GainOf(ResidualModel):
    """``Σ = factor · L_g ĥ^(r−1)``: ``factor = −2`` flips the nominal input gain's sign."""

    def __init__(self, cbf, factor: float) -> None:
        super().__init__(cbf.relative_degree, cbf.system.control_dim)
        self.cbf, self.factor = cbf, factor

    def forward(self, x, t, history=None):
        gain = self.cbf.jet(x, t).gain
        return Remainder(torch.zeros(x.shape[0], self.relative_degree, dtype=x.dtype), self.factor * gain)


def _unicycle_rows(cbf, n=200):
    gen = torch.Generator().manual_seed(2)
    x = torch.cat([4 * torch.rand(n, 2, generator=gen, dtype=F64) - 2, 6 * torch.rand(n, 1, generator=gen, dtype=F64)], 1)
    t = torch.zeros(n, dtype=F64)
    u = torch.randn(n, 1, generator=gen, dtype=F64)
    r = cbf.relative_degree
    return {"x": x, "t": t, "u": u, "u_lower": torch.zeros(n, r - 1, 1, dtype=F64), "targets": torch.zeros(n, r, dtype=F64),
            "h": cbf.barrier.h(x, t)}


def test_a_flipped_input_gain_warns_and_a_correct_one_does_not():
    nominal = hocbf.make_system("unicycle")
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), nominal, K=[1, 6])
    rows = _unicycle_rows(cbf)
    bad = model_findings(model_checks(cbf, GainOf(cbf, -2.0), rows), "circle")
    assert [f.code for f in bad] == ["gain-flip"]
    with pytest.warns(LearningWarning, match="contradicts the nominal one's sign.*exploration_std"):
        warn("study x: cell 'a'", bad)
    good = model_findings(model_checks(cbf, GainOf(cbf, 0.3), rows), "circle")
    assert good == []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn("study x", good)
    assert summary(good) == "ok" and summary(bad) == "gain-flip"


def test_rollout_checks_name_a_learned_filter_less_safe_or_more_infeasible_than_the_nominal():
    nominal = {"safe_rate": 0.67, "qp_infeasible_steps": 949, "trajectories": 20, "mean_steps": 400}
    learned = {"safe_rate": 0.3, "qp_infeasible_steps": 8000, "trajectories": 20, "mean_steps": 400}
    assert [f.code for f in rollout_findings(learned, nominal)] == ["infeasible", "less-safe"]
    fine = {"safe_rate": 1.0, "qp_infeasible_steps": 900, "trajectories": 20, "mean_steps": 400}
    assert rollout_findings(fine, nominal) == []
    # safe by keeping away (the delayed double integrator): named, with the predictor in the advice
    stalled = [f for f in rollout_findings({**fine, "goal_rate": 0.0}, {**nominal, "goal_rate": 0.95})]
    assert [f.code for f in stalled] == ["stalls"] and "predict" in stalled[0].advice
    assert rollout_findings({**fine, "goal_rate": 0.9}, {**nominal, "goal_rate": 0.95}) == []  # within 10 points
    assert rollout_findings({**fine, "goal_rate": float("nan")}, {**nominal, "goal_rate": float("nan")}) == []
    # against the oracle where it ran: a nominal filter that cuts through reaches the goal more often
    oracle = {"goal_rate": 0.9}
    assert rollout_findings({**fine, "goal_rate": 0.85}, {**nominal, "goal_rate": 1.0}, oracle) == []
    assert "the oracle filter from 90%" in rollout_findings({**fine, "goal_rate": 0.5}, nominal, oracle)[0].text
    assert rollout_findings({**fine, "goal_rate": 0.5}, {**nominal, "goal_rate": 0.55}, {"goal_rate": float("nan")}) == []


def test_bad_ensemble_settings_are_named_errors():
    with pytest.raises(ConfigError, match="ensemble size"):
        TrainConfig(ensemble=0)
    with pytest.raises(ConfigError, match="ensemble size"):
        MLPResidual(2, 1, 3, members=0)
    for kappa in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="margin_kappa"):
            TrainConfig(margin_kappa=kappa)
    with pytest.raises(ConfigError, match="calib_rollouts"):
        TrainConfig(calib_rollouts=-1)


def test_an_ensemble_checkpoint_round_trips_and_a_single_network_one_says_what_it_lacks(tmp_path):
    nominal = hocbf.make_system("unicycle")
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), nominal, K=[1, 6])
    model = MLPResidual.for_hocbf(cbf, hidden=(8,), members=3)
    with torch.no_grad():
        model.kappa.fill_(1.5)
        model.trust_level.fill_(0.2)
    x, t = torch.randn(5, 3, dtype=F64), torch.zeros(5, dtype=F64)
    path = save_residuals(tmp_path / "ens.pt", [model])
    back = load_residuals(path, cbf)[0]
    assert back.members == 3
    for name in ("delta", "sigma", "margin"):
        torch.testing.assert_close(getattr(back(x, t), name), getattr(model(x, t), name))
    old = MLPResidual.for_hocbf(cbf, hidden=(8,))
    path = save_residuals(tmp_path / "old.pt", [old])
    payload = torch.load(path, weights_only=True)
    for entry in payload["entries"]:  # the format before ensembles: no "members"
        cfg = json.loads(entry["config"])
        del cfg["members"]
        entry["config"] = json.dumps(cfg)
    torch.save(payload, path)
    with pytest.warns(LearningWarning, match="single-network checkpoint.*lacks the ensemble's spread"):
        legacy = load_residuals(path, cbf)[0]
    assert legacy.members == 1
    torch.testing.assert_close(legacy(x, t).delta, old(x, t).delta)


def test_training_rows_stop_where_a_rollout_got_away():
    from hocbf.learning.trainer import kept_steps

    h = torch.tensor([[[2.0, 5.0], [1.0, 4.0], [-1.0, 3.0], [-2.5, 2.0], [-50.0, 1.0]],
                      [[2.0, 5.0], [1.0, 4.0], [0.5, -4.0], [0.2, -6.0], [0.1, -9.0]],
                      [[2.0, 5.0], [1.0, 4.0], [0.5, 3.0], [0.2, 2.0], [0.1, 1.0]]], dtype=F64)
    depth = torch.tensor([2.0, 5.0], dtype=F64)  # the starts' median |h|
    steps = torch.tensor([4, 4, 3])
    # run 0 passes -2 (barrier 0) at sample 3; run 1 passes -5 (barrier 1) at sample 3; run 2 never (stopped at 3)
    assert kept_steps(h, steps, depth).tolist() == [3, 3, 3]
    assert kept_steps(h, steps, 100 * depth).tolist() == [4, 4, 3]


def test_exploration_noise_is_in_each_inputs_units():
    from hocbf.learning.exploration import ExplorationNoise, input_scale

    class Quadish(hocbf.System):
        state_dim, control_dim = 1, 2
        control_bounds = ((0.0, -0.5), (20.0, 0.5))

        def f(self, x, t):
            return torch.zeros_like(x)

        def g(self, x, t):
            return torch.ones(x.shape[0], 1, 2, dtype=x.dtype)

    torch.testing.assert_close(input_scale(Quadish()), torch.tensor([10.0, 0.5], dtype=F64))
    assert input_scale(Quadish(control_bounds=None)) is None
    unicycle = hocbf.make_system("unicycle")
    torch.testing.assert_close(input_scale(unicycle), torch.ones(1, dtype=F64))  # |ω| <= 1: unchanged noise
    from hocbf.controller import as_controller

    zero = as_controller(lambda x, t: torch.zeros(x.shape[0], 2, dtype=x.dtype))
    noise = ExplorationNoise(zero, 0.3, torch.Generator().manual_seed(0), input_scale(Quadish()))
    u = noise(torch.zeros(20000, 1, dtype=F64), torch.zeros(20000, dtype=F64))
    torch.testing.assert_close(u.std(0), torch.tensor([3.0, 0.15], dtype=F64), rtol=0.03, atol=0)


class TwoInputs(hocbf.System):
    """x' = u_0 (one state, two inputs: u_1 never moves x)."""

    state_dim, control_dim = 1, 2

    def f(self, x, t):
        return torch.zeros_like(x)

    def g(self, x, t):
        return torch.tensor([[1.0, 0.0]], dtype=x.dtype).expand(x.shape[0], 1, 2)


def test_an_input_absent_from_the_nominal_row_gets_no_learned_gain():
    from hocbf.learning.mlp import entering
    from hocbf.learning.trainer import fit_residual

    # the rule is relative: a tiny gain in small units enters, a structural zero does not
    gain = torch.tensor([[1e-7, 0.0, 3.0], [2e-7, 0.0, -1.0]], dtype=F64)
    assert entering(gain, torch.tensor([1e8, 1.0, 1.0], dtype=F64)).tolist() == [True, False, True]
    assert entering(torch.zeros(2, 2, dtype=F64), torch.ones(2, dtype=F64)).tolist() == [True, True]
    # closed-loop data where u_1 follows the state: the real gain of u_0 is 0.7, u_1 has none
    cbf = HOCBF.exponential(Position(), TwoInputs(), K=[1.0])
    gen = torch.Generator().manual_seed(0)
    x = 4 * torch.rand(400, 1, generator=gen, dtype=F64) - 2
    u = torch.cat([torch.randn(400, 1, generator=gen, dtype=F64), 3 * x + 0.01 * torch.randn(400, 1, generator=gen,
                                                                                              dtype=F64)], 1)
    rows = {"x": x, "t": torch.zeros(400, dtype=F64), "u": u, "u_lower": torch.zeros(400, 0, 2, dtype=F64),
            "targets": 0.7 * u[:, :1] + 0.2 * x}
    model = MLPResidual.for_hocbf(cbf, hidden=(16, 16), members=3)
    fit_residual(model, cbf, rows, TrainConfig(epochs=30, min_steps=300, batch_size=64), seed=0)
    with torch.no_grad():
        sigma = model(x, rows["t"]).sigma
    assert float(sigma[:, 1].abs().max()) == 0.0  # u_1 cannot help the row, so the QP will not use it
    assert abs(float(sigma[:, 0].mean()) + 0.3) < 0.1, float(sigma[:, 0].mean())  # u_0's gain error is learned
