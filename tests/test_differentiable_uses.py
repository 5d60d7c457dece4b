"""The shipped uses of the differentiable filter (issue 25, item 4), run with ``--quick`` (the slow suite).

``studies/differentiable/train_through_filter.py`` trains a policy through experiment 3's learned filter by
backpropagation through a checkpointed rollout: its JSON holds rates in [0, 1] and a loss on fixed starts that
training lowered (it would not move if no gradient reached the policy).
"""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "studies" / "differentiable"


def load_script(name: str):
    """The module of ``studies/differentiable/<name>.py`` (the folder is not a package)."""
    spec = importlib.util.spec_from_file_location(f"differentiable_{name}", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_train_through_filter_quick_lowers_its_loss_and_writes_sane_rates(tmp_path):
    script = load_script("train_through_filter")
    script.main(["--quick", "--seed", "0", "--out", str(tmp_path)])
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["quick"] and result["settings"]["differentiable"] == "checkpoint"
    assert len(result["losses"]) == result["settings"]["iterations"] and result["nonfinite_steps"] == 0
    assert all(math.isfinite(v) and v > 0 for v in result["losses"] + result["grad_norms"])
    assert result["final_loss"] < result["initial_loss"]  # gradients reached the policy through the filter
    for name, row in result["evaluation"].items():
        for key in ("safe_rate", "safe_rate_tol", "goal_rate"):
            assert 0.0 <= row[key] <= 1.0, (name, key)
        assert row["safe_rate"] <= row["safe_rate_tol"] and row["trajectories"] == 20  # [quick] evaluation starts
        assert math.isfinite(row["min_h"])
    assert result["train_cpu_seconds"] > 0 and result["residual_train_seconds"] > 0
    assert (tmp_path / "trajectories.png").stat().st_size > 10_000 and (tmp_path / "loss.png").stat().st_size > 5_000
