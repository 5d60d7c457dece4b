"""End-to-end MuJoCo studies (``pytest -m slow``; about a CPU minute each): a --quick run through the CLI and
the full mujoco-moving study's claim, the learned filter with its margin safe where the nominal one is not."""
from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from hocbf.cli import main
from hocbf.study import Study, load_study

STUDIES = Path(__file__).resolve().parents[1] / "studies"

pytestmark = pytest.mark.slow


def test_mujoco_moving_quick_runs_through_the_cli(tmp_path, monkeypatch):
    pytest.importorskip("mujoco")
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(STUDIES / "mujoco-moving.toml"), "--quick", "--out", "out", "--no-progress"]) == 0
    table = pd.read_parquet(tmp_path / "out" / "results.parquet")
    oracle = table[table["method"] == "oracle"]
    assert oracle["note"].str.contains("has no model").all()
    starts = load_study(STUDIES / "mujoco-moving.toml", quick=True).evaluation.starts  # the --quick starts
    assert (table.loc[table["method"] != "oracle", "trajectories"] == starts).all()
    assert (table["nonfinite"] == 0).all()


def test_mujoco_moving_learned_is_safe_where_nominal_is_not(tmp_path, monkeypatch):
    pytest.importorskip("mujoco")
    monkeypatch.chdir(tmp_path)
    table = Study.from_file(STUDIES / "mujoco-moving.toml").run(tmp_path / "out", progress=False)
    r = table.set_index("method")
    assert r.loc["nominal", "unsafe"] >= 3  # the kinematic nominal is unsafe on the robot
    assert r.loc["learned", "unsafe"] == 0
    assert r.loc["learned-nomargin", "unsafe"] >= 1  # the margin is what makes it safe
