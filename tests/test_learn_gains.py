"""The shipped use ``studies/differentiable/learn_gains.py`` (issue 25) end to end, with ``--quick``."""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "studies" / "differentiable" / "learn_gains.py"


@pytest.mark.slow
def test_learn_gains_quick_moves_the_gains_and_scores_both(tmp_path):
    spec = importlib.util.spec_from_file_location("learn_gains", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    report = module.main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "learn-gains.json").read_text())
    assert saved["results"] == json.loads(json.dumps(report["results"]))
    assert (tmp_path / "learn-gains.png").stat().st_size > 10_000
    history = saved["history"]
    assert len(history) == 3 and all(math.isfinite(h["loss"]) for h in history)
    # a gradient reached K through the rollouts: Adam moved it (a zero gradient leaves it where it was)
    assert history[1]["K"] != history[0]["K"]
    assert history[0]["K"] == [1.0, 6.0]
    for name in ("hand-picked", "learned"):
        row = saved["results"][name]
        assert row["trajectories"] == 20
        for key in ("safe_rate", "safe_rate_tol", "goal_rate"):
            assert 0.0 <= row[key] <= 1.0
    assert saved["results"]["hand-picked"]["K"] == [1.0, 6.0]
