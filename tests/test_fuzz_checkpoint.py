"""Fuzzing the checkpoint loader: random bytes, cut files and random payloads are refused with a `CheckpointError`."""
from __future__ import annotations

import json

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hocbf
from hocbf import HOCBF, CheckpointError

pytest.importorskip("hocbf.learning.checkpoint", reason="hocbf.learning.checkpoint is not installed yet")
from hocbf.learning import MLPResidual, load_residuals, save_residuals  # noqa: E402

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
