"""Initial-state samplers and the evaluated methods."""
from __future__ import annotations

import math

import pytest
import torch

import hocbf
from hocbf.study.methods import METHODS, ClippedController, without_margin
from hocbf.study.sampler import BoxSampler, ListSampler, WithIncluded


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_box_sampler_positions_in_box_heading_toward_goal():
    s = BoxSampler(3, (-2.5, -2.5), (-1.5, -1.5), heading="goal", heading_std=0.1, goal=(2.5, 2.5))
    x = s(2000, gen())
    assert x.shape == (2000, 3) and x.dtype == torch.float64
    assert bool((x[:, :2] >= -2.5).all() and (x[:, :2] <= -1.5).all())
    toward = torch.atan2(2.5 - x[:, 1], 2.5 - x[:, 0])
    err = x[:, 2] - toward
    assert abs(float(err.mean())) < 0.01 and abs(float(err.std()) - 0.1) < 0.01
    # the box is covered: every quarter of it holds about a quarter of the starts
    quarter = ((x[:, 0] < -2.0) & (x[:, 1] < -2.0)).double().mean()
    assert abs(float(quarter) - 0.25) < 0.04


def test_box_sampler_is_seeded():
    s = BoxSampler(3, (-2.5, -2.5), (-1.5, -1.5), heading="goal", heading_std=0.1, goal=(2.5, 2.5))
    assert torch.equal(s(7, gen(3)), s(7, gen(3)))
    assert not torch.equal(s(7, gen(3)), s(7, gen(4)))


def test_box_sampler_fixed_heading_and_fill():
    s = BoxSampler(4, (0.0, 0.0), (1.0, 1.0), position=(0, 1), heading=0.5, heading_index=3,
                   fill=(0.0, 0.0, 7.0, 0.0))
    x = s(5, gen())
    assert torch.allclose(x[:, 3], torch.full((5,), 0.5, dtype=torch.float64)) and bool((x[:, 2] == 7.0).all())


def test_heading_goal_needs_goal():
    with pytest.raises(hocbf.ConfigError, match="goal"):
        BoxSampler(3, (0, 0), (1, 1), heading="goal")


def test_list_and_included_starts():
    lst = ListSampler([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    assert lst(5, gen()).tolist() == [[0, 0, 0], [1, 1, 1], [0, 0, 0], [1, 1, 1], [0, 0, 0]]
    inc = WithIncluded([[-2.5, -2.5, math.pi / 3]], lst)
    x = inc(2, gen())
    assert x.shape == (3, 3) and x[0].tolist() == [-2.5, -2.5, math.pi / 3]


def test_none_method_clips_to_the_box(unicycle):
    ctrl = hocbf.make_controller("go-to-goal", system=unicycle, goal=(2.5, 2.5), k=5.0)
    clipped = ClippedController(ctrl, unicycle)
    x = torch.tensor([[0.0, 0.0, math.pi], [0.0, 0.0, math.pi / 4 + 0.01]], dtype=torch.float64)
    t = torch.zeros(2, dtype=torch.float64)
    raw, u = ctrl(x, t), clipped(x, t)
    assert float(raw.abs().max()) > 1 and bool((u.abs() <= 1).all())
    assert torch.allclose(u[1], raw[1])  # inside the box: unchanged


class _Constant(hocbf.ResidualModel):
    def __init__(self) -> None:
        super().__init__(2, 1, "all")
        self.weight = torch.nn.Parameter(torch.ones(1, dtype=torch.float64))

    def forward(self, x, t):
        B = x.shape[0]
        return hocbf.Remainder(self.weight * torch.ones(B, 2, dtype=x.dtype), torch.zeros(B, 1, dtype=x.dtype),
                               torch.full((B,), 0.3, dtype=x.dtype))


def test_without_margin_shares_the_network():
    model = _Constant()
    x, t = torch.zeros(4, 3, dtype=torch.float64), torch.zeros(4, dtype=torch.float64)
    off = without_margin(model)
    assert off(x, t).margin is None and torch.equal(off(x, t).delta, model(x, t).delta)
    with torch.no_grad():
        model.weight.fill_(2.0)
    assert float(off(x, t).delta[0, 0].detach()) == 2.0


def test_methods_and_their_trainings():
    assert list(METHODS) == ["none", "nominal", "learned", "learned-nomargin", "learned-top", "oracle"]
    assert METHODS["learned"].training == METHODS["learned-nomargin"].training
    assert METHODS["learned"].training.orders == "all" and METHODS["learned"].training.margin == "conformal"
    assert METHODS["learned-top"].training.orders == "top" and METHODS["learned-top"].training.margin == "off"
    assert all(METHODS[m].training is None for m in ("none", "nominal", "oracle"))
