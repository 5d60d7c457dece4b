"""Checkpoints: identical outputs after a round trip; truncated, foreign and mismatched files refused."""
from __future__ import annotations

import os

import pytest
import torch

import hocbf
from hocbf import HOCBF, CheckpointError
from hocbf.learning import MLPResidual, load_residual, load_residuals, save_residual, save_residuals
from hocbf.learning.checkpoint import read_checkpoint


@pytest.fixture
def setup():
    nominal = hocbf.make_system("unicycle")
    bar = hocbf.make_barrier("moving-circle", center=(-2, 0), velocity=(0.06, 0), radius=0.5)
    cbf = HOCBF.exponential(bar, nominal, K=[1, 6])
    torch.manual_seed(0)
    model = MLPResidual.for_hocbf(cbf, hidden=(32, 32))
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(64, 3, generator=gen, dtype=torch.float64)
    t = torch.rand(64, generator=gen, dtype=torch.float64)
    model.set_standardization(x, t, torch.randn(64, 1, generator=gen, dtype=torch.float64),
                              torch.randn(64, 2, generator=gen, dtype=torch.float64))
    model.margin.fill_(0.0125)
    return nominal, bar, cbf, model, x, t


def test_round_trip_gives_identical_outputs(setup, tmp_path):
    nominal, bar, cbf, model, x, t = setup
    path = save_residual(tmp_path / "res.pt", model, extra={"note": "test"})
    loaded = load_residual(path, cbf)
    a, b = model(x, t), loaded(x, t)
    assert torch.equal(a.delta, b.delta) and torch.equal(a.sigma, b.sigma) and torch.equal(a.margin, b.margin)
    assert loaded.config() == model.config()
    assert read_checkpoint(path)[1] == {"note": "test"}
    torch.load(path, weights_only=True)  # plain data only
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]  # the atomic write left no temp file


def test_several_residuals_and_a_top_order_one(setup, tmp_path):
    nominal, bar, cbf, model, x, t = setup
    top = MLPResidual.for_hocbf(cbf, orders="top", hidden=(8,))
    top.use_margin = False
    path = save_residuals(tmp_path / "two.pt", [model, top])
    a, b = load_residuals(path, [cbf, cbf])
    assert b.orders == "top" and not b.use_margin and torch.equal(b(x, t).delta, top(x, t).delta)


def test_mismatched_checkpoint_is_refused(setup, tmp_path):
    nominal, bar, cbf, model, x, t = setup
    path = save_residual(tmp_path / "res.pt", model)
    other_bar = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), nominal, K=[1, 6])
    with pytest.raises(CheckpointError, match="trained for barrier MovingCircle"):
        load_residual(path, other_bar)
    moved = hocbf.make_barrier("moving-circle", center=(-2, 0), velocity=(0.1, 0), radius=0.5)
    with pytest.raises(CheckpointError, match="retrain for this barrier"):
        load_residual(path, HOCBF.exponential(moved, nominal, K=[1, 6]))
    with pytest.raises(CheckpointError, match="trained for system unicycle"):
        load_residual(path, HOCBF.exponential(bar, nominal.with_params(L=0.13), K=[1, 6]))
    with pytest.raises(CheckpointError, match="2 barrier"):
        load_residuals(path, [cbf, cbf])


def test_truncated_and_foreign_files_are_refused(setup, tmp_path):
    nominal, bar, cbf, model, x, t = setup
    path = save_residual(tmp_path / "res.pt", model)
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable hocbf checkpoint"):
        load_residual(tmp_path / "cut.pt", cbf)
    torch.save({"state_dict": model.state_dict()}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a hocbf residual checkpoint"):
        load_residual(tmp_path / "foreign.pt", cbf)
    torch.save(model, tmp_path / "pickled.pt")  # a whole pickled module: refused by weights_only
    with pytest.raises(CheckpointError, match="not a readable"):
        load_residual(tmp_path / "pickled.pt", cbf)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_residual(tmp_path / "missing.pt", cbf)
    with pytest.raises(CheckpointError, match="pass the barrier"):
        load_residual(path)  # obstacle-relative features need the barrier's center_at


@pytest.mark.parametrize("name, value, words", [
    ("margin", -1e9, ["margin = -1e+09 < 0", "loosen"]), ("margin", float("nan"), ["margin holds NaN/inf"]),
    ("margin", float("inf"), ["margin holds NaN/inf"]), ("margin", -1e-6, ["< 0"]),
    ("in_std", 0.0, ["in_std must be > 0"]), ("out_scale", -1.0, ["out_scale must be > 0"]),
    ("net.0.weight", float("nan"), ["net.0.weight holds NaN/inf"]), ("sigma_scale", float("inf"), ["NaN/inf"])])
def test_checkpoint_that_would_switch_the_filter_off_is_refused(setup, tmp_path, name, value, words):
    """A margin of -1e9 made a >= b + margin always hold: it loaded and the filter was off."""
    nominal, bar, cbf, model, x, t = setup
    path = save_residual(tmp_path / "res.pt", model)
    payload = torch.load(path, weights_only=True)
    state = payload["entries"][0]["state_dict"]
    state[name] = torch.full_like(state[name], value)
    torch.save(payload, path)
    with pytest.raises(CheckpointError) as info:
        load_residual(path, cbf)
    for word in [str(path), "residual 0", *words]:
        assert word in str(info.value), (word, str(info.value))


def test_checkpoint_keeps_the_margin_calibration(setup, tmp_path):
    nominal, bar, cbf, model, x, t = setup
    model.margin_calibration = {"margin": 0.0125, "n": 3, "rows": 40, "scope": "trajectory", "nominal": 0.95,
                                "rank": 3, "achieved": 0.75}
    model.training_rows = 123
    loaded = load_residual(save_residual(tmp_path / "res.pt", model), cbf)
    assert loaded.margin_calibration == model.margin_calibration and loaded.training_rows == 123
    for bad in ({"n": "3"}, [1], {"margin": float("nan"), "n": 1, "nominal": 0.9, "achieved": 0.5}):
        model.margin_calibration = bad
        path = save_residual(tmp_path / "bad.pt", model)
        with pytest.raises(CheckpointError, match="margin_calibration"):
            load_residual(path, cbf)
