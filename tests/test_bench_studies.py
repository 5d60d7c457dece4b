"""The benchmark suite (issue 20, ``studies/bench/``): every case runs with --quick through the CLI and gives
one row per method and training seed (``pytest -m slow``; about a CPU minute each)."""
from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from hocbf.cli import main
from hocbf.study import load_study

BENCH = sorted((Path(__file__).resolve().parents[1] / "studies" / "bench").glob("*.toml"))
METHODS = ["nominal", "learned", "learned-nomargin", "oracle"]


def test_the_suite_has_its_cases():
    assert {p.stem for p in BENCH} >= {"quadrotor-mass", "cartpole-pole", "unicycle-noise-lag",
                                       "double-integrator-gain-bias", "double-integrator-delay", "acc-mass"}


@pytest.mark.parametrize("path", BENCH, ids=lambda p: p.stem)
def test_each_case_sweeps_three_training_seeds(path):
    config = load_study(path, quick=True)
    assert list(config.evaluation.methods) == METHODS
    assert sorted(c.params["train.seed"] for c in config.cells) == [0, 1, 2]  # --quick keeps every seed


@pytest.mark.slow
@pytest.mark.parametrize("path", BENCH, ids=lambda p: p.stem)
def test_quick_run_gives_four_methods_by_three_seeds(path, tmp_path):
    config = load_study(path, quick=True)
    assert main(["run", str(path), "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    table = pd.read_parquet(tmp_path / "results.parquet")
    assert len(table) == 12 and (table["status"] == "ok").all(), table.get("error")
    assert sorted(table["train.seed"].astype(int).unique()) == [0, 1, 2]
    for seed in (0, 1, 2):
        rows = table[table["train.seed"].astype(int) == seed]
        assert list(rows["method"]) == METHODS
    ran = table if "note" not in table else table[table["note"].fillna("") == ""]  # oracle: no plant model
    assert (ran["trajectories"] == config.evaluation.starts).all()
    assert ran["min_h"].notna().all() and ran["safe_rate"].between(0, 1).all()
