"""Third audit round, checkpoints: no meta, absurd sizes, mistyped counts, file modes; a NaN state to a policy."""
from __future__ import annotations

import json
import math
import os
import stat

import pytest
import torch

import hocbf
from hocbf import HOCBF, CheckpointError, NonFiniteError
from hocbf.learning import LearningWarning, MLPResidual, checkpoint, load_residuals, save_residuals
from hocbf.learning.history import HistoryResidual

F64 = torch.float64
UNICYCLE = hocbf.make_system("unicycle")
CBF = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), UNICYCLE, K=[1.0, 6.0])
OTHER = HOCBF.exponential(hocbf.make_barrier("circle", center=(3.0, 3.0), radius=0.2), UNICYCLE, K=[1.0, 6.0])


def edited(tmp_path, edit, model: MLPResidual | None = None, name: str = "edited.pt"):
    """A checkpoint of ``model`` (a small one for `CBF`) whose config went through ``edit(cfg)``."""
    path = save_residuals(tmp_path / name, [model or MLPResidual.for_hocbf(CBF, hidden=(4,))])
    payload = torch.load(path, weights_only=True)
    cfg = json.loads(payload["entries"][0]["config"])
    edit(cfg)
    payload["entries"][0]["config"] = json.dumps(cfg)
    torch.save(payload, path)
    return path


def refused(path, cbfs, *words):
    with pytest.raises(CheckpointError) as info:
        load_residuals(path, cbfs)
    for word in [str(path), *words]:
        assert word in str(info.value), (word, str(info.value))
    return str(info.value)


# --- 1. a checkpoint without meta skipped every identity check -------------------------------------------

@pytest.mark.parametrize("how", ["removed", "null"])
def test_a_checkpoint_without_meta_is_refused_not_loaded_for_any_barrier(tmp_path, how):
    path = edited(tmp_path, lambda cfg: cfg.pop("meta") if how == "removed" else cfg.update(meta=None))
    for cbfs in ([OTHER], [CBF], None):  # it loaded for another barrier, with no check at all
        refused(path, cbfs, "residual 0", "no meta", "retrain", "save_residuals")


@pytest.mark.parametrize("facts", [["barrier", "barrier_repr"], ["system"], ["params"]])
def test_meta_without_the_identity_facts_does_not_skip_their_check(tmp_path, facts):
    path = edited(tmp_path, lambda cfg: [cfg["meta"].pop(k) for k in facts])
    refused(path, [OTHER], "meta lacks", *facts, "retrain")


def test_a_model_saved_without_for_hocbf_is_refused_for_a_barrier_and_loads_unchecked(tmp_path):
    """hocbf writes ``meta = {}`` for a hand-built model: it cannot be checked against a HOCBF, so it is refused
    for one; with no system or barrier to check (``load_residuals(path)``) it loads as before."""
    path = save_residuals(tmp_path / "bare.pt", [MLPResidual(2, 2, in_dim=3, hidden=(4,))])
    refused(path, [CBF], "meta lacks", "system", "barrier", "MLPResidual.for_hocbf")
    (model,) = load_residuals(path)
    assert model.meta == {} and model.hidden == [4]


def test_legacy_single_network_checkpoints_still_load_with_their_warning(tmp_path):
    path = edited(tmp_path, lambda cfg: cfg.pop("members"))  # written before ensembles, with meta
    with pytest.warns(LearningWarning, match="single-network checkpoint"):
        (model,) = load_residuals(path, [CBF])
    assert model.members == 1
    refused(path, [OTHER], "trained for barrier")


# --- 2. a config that implies far more weights than are stored -------------------------------------------

def test_a_config_implying_40_gb_is_refused_before_any_allocation(tmp_path, monkeypatch):
    path = edited(tmp_path, lambda cfg: cfg.update(hidden=[100_000, 100_000]))
    assert path.stat().st_size < 20_000  # a few KB on disk ...

    def never(*args, **kwargs):
        raise AssertionError("the network was built: the 40 GB were asked for")

    monkeypatch.setattr(checkpoint, "MLPResidual", never)  # ... must not be built at all
    message = refused(path, [CBF], "residual 0", "hidden = [100000, 100000]", "10,000,900,003 weights", "40.0 GB",
                      "stores", "corrupt")
    assert "bytes of tensors" in message


@pytest.mark.parametrize("edit, words", [
    (lambda cfg: cfg.update(members=100_000), ["members = 100000"]),
    (lambda cfg: cfg.update(in_dim=10**9), ["in_dim = 1000000000"]),
])
def test_other_fields_that_inflate_the_network_are_named(tmp_path, monkeypatch, edit, words):
    path = edited(tmp_path, edit)
    monkeypatch.setattr(checkpoint, "MLPResidual", lambda *a, **k: pytest.fail("built the network"))
    refused(path, [CBF], "implies", "stores", *words)


@pytest.mark.parametrize("make", [
    lambda: MLPResidual.for_hocbf(CBF, hidden=(4, 3)),
    lambda: MLPResidual.for_hocbf(CBF, hidden=(5,), members=3, dtype="float64"),
    lambda: MLPResidual.for_hocbf(CBF, hidden=(), orders="top"),
    lambda: HistoryResidual.for_hocbf(CBF, history=2, hidden=(6,), members=2),
])
def test_the_size_check_counts_every_kind_of_residual_exactly(tmp_path, make):
    model = make()
    state = dict(model.state_dict())
    cfg = model.config()
    stored = sum(v.numel() * v.element_size() for v in state.values())
    checkpoint._check_size(tmp_path, 0, cfg, state)  # what hocbf writes passes ...
    one_less = {k: v for k, v in state.items() if k != "margin"}  # ... and one float64 less is refused
    with pytest.raises(CheckpointError, match=f"stores {checkpoint._size(stored - 8)} of tensors"):
        checkpoint._check_size(tmp_path, 0, cfg, one_less)
    (back,) = load_residuals(save_residuals(tmp_path / "ok.pt", [model]), [CBF])
    assert back.config() == cfg


# --- 3. a string (or float, bool, zero) count ------------------------------------------------------------

@pytest.mark.parametrize("key, value", [
    ("relative_degree", "2"), ("relative_degree", 2.0), ("relative_degree", True), ("relative_degree", 0),
    ("control_dim", "2"), ("in_dim", 4.5), ("members", "1"), ("members", 0)])
def test_a_mistyped_count_is_named_with_its_value_and_type(tmp_path, key, value):
    path = edited(tmp_path, lambda cfg: cfg.update({key: value}))
    for cbfs in ([CBF], None):  # "relative degree 2, the HOCBF 2", or a raw TypeError without a HOCBF
        refused(path, cbfs, "residual 0", f"{key} = {value!r}", f"({type(value).__name__})", "integer >= 1")


@pytest.mark.parametrize("key, value", [("hidden", ["4"]), ("hidden", 4), ("hidden", [4.0]), ("orders", "some"),
                                        ("dtype", []), ("dtype", "float16")])  # dtype []: found by test_fuzz_checkpoint
def test_a_malformed_hidden_or_orders_is_named(tmp_path, key, value):
    path = edited(tmp_path, lambda cfg: cfg.update({key: value}))
    refused(path, [CBF], "residual 0", f"{key} = {value!r}")


def test_a_mistyped_history_count_is_named(tmp_path):
    path = edited(tmp_path, lambda cfg: cfg.update(history="2"), HistoryResidual.for_hocbf(CBF, hidden=(4,)))
    refused(path, [CBF], "history = '2'", "integer >= 1")


# --- 4. checkpoint files follow the umask, as the results do ---------------------------------------------

@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_a_checkpoint_file_has_the_mode_the_umask_gives(tmp_path, mask, mode):
    old = os.umask(mask)
    try:
        path = save_residuals(tmp_path / "res.pt", [MLPResidual.for_hocbf(CBF, hidden=(4,))])
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == mode
    assert load_residuals(path, [CBF])


# --- 5. a NaN state to the policy controller -------------------------------------------------------------

@pytest.fixture(scope="module")
def policy():
    pytest.importorskip("gymnasium")
    pytest.importorskip("sb3_contrib")
    from hocbf_plugins.policy_controller import PolicyController

    return PolicyController(UNICYCLE, "studies/policies/unicycle-trpo.zip")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -1e300])
def test_a_non_finite_state_to_the_policy_is_named(policy, bad):
    x = torch.tensor([[0.0, 0.0, 0.0], [-1.0, bad, 0.5], [0.0, 0.0, 0.0]], dtype=F64)
    with pytest.raises(NonFiniteError) as info:
        policy(x, torch.zeros(3, dtype=F64))
    message = str(info.value)
    for word in ["controller 'policy'", "state 1 (1 of 3)", "NaN/inf", f"x = {x[1].tolist()}"]:
        assert word in message, (word, message)
    u = policy(x[[0, 2]], torch.zeros(2, dtype=F64))  # a finite batch is unchanged
    assert u.shape == (2, 1) and bool(torch.isfinite(u).all())
