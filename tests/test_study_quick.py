"""A --quick run of every study in studies/ (a few seconds each), through the CLI."""
from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from hocbf.cli import main
from hocbf.study import load_study

STUDIES = sorted((Path(__file__).resolve().parents[1] / "studies").glob("*.toml"))


def test_every_paper_study_is_shipped():
    assert {p.stem for p in STUDIES} >= {"experiment1", "experiment2", "experiment3", "sweep-speed"}


# experiment 1 in the fast suite, every other shipped study (10-40 s each) in the slow one
@pytest.mark.parametrize("path", [pytest.param(p, marks=() if p.stem == "experiment1" else pytest.mark.slow)
                                  for p in STUDIES], ids=lambda p: p.stem)
def test_quick_run(path, tmp_path, capsys):
    if 'name = "policy"' in path.read_text():
        pytest.importorskip("sb3_contrib", reason="the policy controller needs the rl extra")
    config = load_study(path, quick=True)
    assert main(["run", str(path), "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    table = pd.read_parquet(tmp_path / "results.parquet")
    assert len(table) == len(config.cells) * len(config.evaluation.methods)
    assert set(table["method"]) == set(config.evaluation.methods)
    starts = config.evaluation.starts + len(config.sampler.include)
    ran = table if "note" not in table else table[table["note"].fillna("") == ""]  # a note: not run (no model)
    assert len(ran) >= len(table) - len(config.cells) and (ran["trajectories"] == starts).all()
    for method in config.evaluation.methods:
        assert method in printed
    assert "safe_rate" in printed and "residual_rmse" in printed
