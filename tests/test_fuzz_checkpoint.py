"""Fuzzing the checkpoint loader: random bytes, cut files and random payloads are refused with a `CheckpointError`."""
from __future__ import annotations

import json

import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import hocbf
from hocbf import HOCBF, CheckpointError
from hocbf.learning import MLPResidual, load_residuals, save_residuals

FUZZ = settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
CBF = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), hocbf.make_system("unicycle"), K=[1, 6])
GOOD = MLPResidual.for_hocbf(CBF, hidden=(4,)).config()

leaves = st.one_of(st.none(), st.booleans(), st.integers(-3, 3), st.floats(allow_nan=True), st.text(max_size=6),
                   st.sampled_from(["hocbf.residuals", "all", "top", "tanh", "float64", "float32"]),
                   st.just(torch.zeros(2)), st.just(torch.zeros(2, 3, dtype=torch.float64)))
trees = st.recursive(leaves, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
    st.sampled_from(["format", "version", "entries", "extra", "config", "state_dict", *GOOD]), inner, max_size=4),
    max_leaves=10)


@st.composite
def configs(draw):
    """The residual's config with some keys dropped or given other values (as JSON text, the way it is stored)."""
    cfg = dict(GOOD)
    for key in draw(st.lists(st.sampled_from(sorted(GOOD)), max_size=3)):
        if draw(st.booleans()):
            cfg.pop(key, None)
        else:
            cfg[key] = draw(trees)
    try:
        return json.dumps(cfg)
    except (TypeError, ValueError):
        return json.dumps({})


@st.composite
def payloads(draw):
    state = MLPResidual.for_hocbf(CBF, hidden=(4,)).state_dict()
    entry = {"config": draw(configs() | trees), "state_dict": draw(st.just(state) | trees)}
    payload = {"format": "hocbf.residuals", "version": 1, "entries": [entry], "extra": "{}"}
    for key in draw(st.lists(st.sampled_from(sorted(payload)), max_size=2)):
        payload[key] = draw(trees)
    return payload


def refused_or_loaded(path) -> None:
    try:
        (model,) = load_residuals(path, [CBF])
        x = torch.zeros(3, 3, dtype=torch.float64)
        model(x, torch.zeros(3, dtype=torch.float64))  # what loads also runs
    except CheckpointError as exc:
        assert str(path) in str(exc)


@settings(FUZZ, max_examples=80)
@given(payloads())
def test_random_payloads_are_refused_by_name(tmp_path, payload):
    path = tmp_path / "res.pt"
    torch.save(payload, path)
    refused_or_loaded(path)


@settings(FUZZ, max_examples=40)
@given(st.binary(max_size=200))
def test_random_bytes_are_refused(tmp_path, data):
    path = tmp_path / "res.pt"
    path.write_bytes(data)
    with pytest.raises(CheckpointError, match="not a readable"):
        load_residuals(path, [CBF])


@settings(FUZZ, max_examples=40)
@given(st.data())
def test_flipped_bytes_are_refused_or_load_a_whole_model(tmp_path, data):
    path = save_residuals(tmp_path / "res.pt", [MLPResidual.for_hocbf(CBF, hidden=(4,))])
    raw = bytearray(path.read_bytes())
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] ^= data.draw(st.integers(1, 255))
    path.write_bytes(bytes(raw))
    refused_or_loaded(path)


values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([-1e9, -1e-12, 0.0, 1e300, -0.0]))


@st.composite
def tampered(draw):
    """A saved model with some buffers or weights overwritten (NaN, inf, negative, huge) and maybe its
    margin bookkeeping (use_margin, margin_calibration, training_rows) replaced."""
    model = MLPResidual.for_hocbf(CBF, hidden=(4,))
    model.margin.fill_(draw(st.floats(0, 1)))
    state = model.state_dict()
    for name in draw(st.lists(st.sampled_from(sorted(state)), min_size=1, max_size=3)):
        tensor = state[name].clone()
        flat = tensor.view(-1)
        for i in draw(st.lists(st.integers(0, flat.numel() - 1), min_size=1, max_size=3)):
            flat[i] = torch.tensor(draw(values), dtype=torch.float64).to(flat.dtype)  # 1e300 in float32: inf
        state[name] = tensor
    config = model.config()
    for key in draw(st.lists(st.sampled_from(["use_margin", "margin_calibration", "training_rows"]), max_size=2)):
        config[key] = draw(trees | st.fixed_dictionaries(
            {"margin": values, "n": st.integers(-2, 50), "nominal": values, "achieved": values}))
    try:
        text = json.dumps(config)
    except (TypeError, ValueError):
        text = json.dumps(model.config())
    return {"format": "hocbf.residuals", "version": 1, "entries": [{"config": text, "state_dict": state}],
            "extra": "{}"}


@settings(FUZZ, max_examples=150)
@given(tampered())
def test_tampered_values_never_load_a_filter_that_is_off(tmp_path, payload):
    """What loads has a finite margin >= 0, finite weights and scales > 0, and finite outputs; the rest is refused."""
    path = tmp_path / "res.pt"
    torch.save(payload, path)
    try:
        (model,) = load_residuals(path, [CBF])
    except CheckpointError as exc:
        assert str(path) in str(exc) and "residual 0" in str(exc)
        event("refused")
        return
    event("loaded")
    assert 0.0 <= float(model.margin) < float("inf")
    assert all(bool(torch.isfinite(v).all()) for v in model.state_dict().values())
    assert bool((model.in_std > 0).all()) and bool((model.out_scale > 0).all())
    assert isinstance(model.use_margin, bool)
    rem = model(torch.randn(5, 3, dtype=torch.float64), torch.zeros(5, dtype=torch.float64))
    assert bool(torch.isfinite(rem.delta).all()) and bool(torch.isfinite(rem.sigma).all())
