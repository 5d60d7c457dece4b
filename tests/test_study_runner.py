"""The study runner: rows per (cell, method), atomic results, --resume after an interruption, determinism."""
from __future__ import annotations

import copy

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import interrupt_at_cell

from hocbf import ConfigError
from hocbf.study import Study, parse_study, reproducible
from hocbf.study import results as results_io
from hocbf.study import runner
from hocbf.study.scene import build_scene

COLUMNS = ["study", "cell", "method", "u", "L", "trajectories", "unsafe", "safe_rate", "safe_rate_tol", "goal_rate",
           "min_h", "median_min_h", "qp_infeasible", "train_seconds", "eval_seconds", "residual_rmse"]

TINY = {
    "study": {"name": "tiny", "seed": 3},
    "system": {"name": "unicycle", "params": {"r": 0.1, "L": 0.1, "u": 1.0}},
    "barriers": [{"name": "circle", "params": {"center": [-1.2, -1.2], "radius": 0.5}, "K": [1.0, 6.0]}],
    "controller": {"name": "go-to-goal", "params": {"goal": [2.5, 2.5]}},
    "goal": {"center": [2.5, 2.5], "half_width": 0.25},
    "sampler": {"low": [-2.5, -2.5], "high": [-1.5, -1.5], "heading": "goal", "heading_std": 0.1},
    "integration": {"dt": 0.2, "steps": 40},
    "train": {"trajectories": 2, "rounds": 1, "epochs": 1, "min_steps": 5, "hidden": [16, 16], "steps": 30},
    "evaluation": {"starts": 3, "seed": 1, "tolerance": 0.01},
    "sweep": {"cells": [{"u": 0.6}, {"L": 0.13}, {"u": 0.8}]},
}


def tiny(**changes) -> Study:
    raw = copy.deepcopy(TINY)
    for key, value in changes.items():
        raw[key] = {**raw.get(key, {}), **value}
    return Study(parse_study(raw, "tiny.toml"))


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    return out, tiny().run(out, progress=False)


def test_one_row_per_cell_and_method(full_run):
    out, table = full_run
    assert list(table.columns[:5]) == ["study", "cell", "method", "u", "L"]
    assert set(COLUMNS) <= set(table.columns)
    assert len(table) == 3 * 6
    assert list(table["cell"].unique()) == ["u=0.6", "L=0.13", "u=0.8"]
    assert list(table["method"][:6]) == ["none", "nominal", "learned", "learned-nomargin", "learned-top", "oracle"]
    # the swept parameters hold the real values, the nominal one where a cell leaves it
    assert table.loc[table["cell"] == "L=0.13", ["u", "L"]].drop_duplicates().values.tolist() == [[1.0, 0.13]]
    assert table.loc[table["cell"] == "u=0.6", ["u", "L"]].drop_duplicates().values.tolist() == [[0.6, 0.1]]
    assert (table["trajectories"] == 3).all()
    assert np.allclose(table["safe_rate"], 1 - table["unsafe"] / table["trajectories"])
    assert (table["safe_rate_tol"] >= table["safe_rate"]).all()
    learned = table["method"].str.startswith("learned")
    assert table.loc[learned, "residual_rmse"].notna().all() and table.loc[~learned, "residual_rmse"].isna().all()
    assert (table.loc[learned, "train_seconds"] > 0).all() and (table.loc[~learned, "train_seconds"] == 0).all()


def test_results_files_match_the_table(full_run):
    out, table = full_run
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), table)
    csv = pd.read_csv(out / "results.csv")
    assert list(csv.columns) == list(table.columns) and len(csv) == len(table)
    assert np.allclose(csv["min_h"], table["min_h"], rtol=0, atol=0)
    assert not list(out.glob(".*.tmp"))  # no temporary file left behind
    manifest = results_io.read_manifest(out)
    assert manifest["study"] == "tiny" and manifest["fingerprint"] == tiny().config.fingerprint


def test_rows_count_what_the_rollouts_did(full_run):
    out, table = full_run
    config = tiny().config
    for cell in config.cells:
        arrays = results_io.load_trajectories(out, cell.index)
        assert set(arrays) == set(config.evaluation.methods)
        starts = {m: a["x"][:, 0] for m, a in arrays.items()}
        for m in starts:  # every method starts from the same seeded states
            assert np.array_equal(starts[m], starts["none"])
        for method, a in arrays.items():
            row = table[(table["cell"] == cell.name) & (table["method"] == method)].iloc[0]
            min_h = a["min_h"]
            assert row["unsafe"] == int((min_h < 0).sum())
            assert row["safe_rate_tol"] == float((min_h >= -0.01).mean())
            assert row["min_h"] == float(min_h.min())
            assert row["goal_rate"] == float(a["reached_goal"].mean())


@pytest.mark.slow
def test_interrupted_run_resumes_to_the_same_table(full_run, tmp_path, monkeypatch):
    _, uninterrupted = full_run
    calls, real_run_cell = interrupt_at_cell(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        tiny().run(tmp_path, progress=False)
    partial = results_io.read_results(tmp_path)
    assert list(partial["cell"].unique()) == ["u=0.6"]  # the finished cell was kept

    calls.clear()
    monkeypatch.setattr(runner, "run_cell", lambda config, cell, progress=False: (calls.append(cell.name),
                                                                                real_run_cell(config, cell))[1])
    resumed = tiny().run(tmp_path, resume=True, progress=False)
    assert calls == ["L=0.13", "u=0.8"]  # the finished cell is skipped
    pd.testing.assert_frame_equal(reproducible(resumed), reproducible(uninterrupted))
    pd.testing.assert_frame_equal(reproducible(pd.read_parquet(tmp_path / "results.parquet")),
                                  reproducible(uninterrupted))

    calls.clear()  # everything finished: a second resume runs nothing
    again = tiny().run(tmp_path, resume=True, progress=False)
    assert calls == [] and again.equals(resumed)


def test_resume_refuses_another_configuration(full_run, tmp_path):
    out, _ = full_run
    other = tmp_path / "other"
    other.mkdir()
    for name in ("study.json", "results.csv", "results.parquet"):
        (other / name).write_bytes((out / name).read_bytes())
    with pytest.raises(ConfigError, match="another configuration"):
        tiny(evaluation={"starts": 4}).run(other, resume=True, progress=False)


def test_fresh_run_replaces_old_results(tmp_path):
    # a fresh run deletes what the last run of the study declared (cell-001 of its two cells), nothing else
    methods = {"methods": ["none", "nominal"]}
    tiny(evaluation=methods, sweep={"cells": [{"u": 0.7}, {"u": 0.9}]}).run(tmp_path, progress=False)
    assert (tmp_path / "trajectories" / "cell-001.npz").exists()
    study = tiny(evaluation=methods, sweep={"cells": [{"u": 0.7}]})
    first = study.run(tmp_path, progress=False)
    assert not (tmp_path / "trajectories" / "cell-001.npz").exists()
    second = study.run(tmp_path, progress=False)
    pd.testing.assert_frame_equal(reproducible(first), reproducible(second))
    (tmp_path / "trajectories" / "cell-009.npz").write_bytes(b"not written by hocbf")
    with pytest.raises(ConfigError, match=r"holds files that no hocbf run .*trajectories/cell-009.npz"):
        study.run(tmp_path, progress=False)
    assert (tmp_path / "trajectories" / "cell-009.npz").read_bytes() == b"not written by hocbf"


def test_oracle_filters_on_the_real_model():
    config = tiny().config
    scene = build_scene(config, config.cells[1])
    assert scene.oracle_filter.system.params == {"r": 0.1, "L": 0.13, "u": 1.0}
    assert scene.nominal_filter.system.params == {"r": 0.1, "L": 0.1, "u": 1.0}
    assert scene.oracle_filter.cbfs[0].system is scene.real


def test_methods_subset_skips_training(tmp_path, monkeypatch):
    def no_training(*args, **kwargs):
        raise AssertionError("no method needs a residual")

    monkeypatch.setattr(runner, "train", no_training)
    table = tiny(evaluation={"methods": ["nominal", "oracle", "none"]}).run(tmp_path, progress=False)
    assert list(table["method"][:3]) == ["nominal", "oracle", "none"]


def test_single_thread_is_restored():
    before = torch.get_num_threads()
    with runner.single_thread():
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


@pytest.mark.slow
def test_workers_give_the_same_table(full_run, tmp_path):
    _, table = full_run
    parallel = tiny().run(tmp_path, workers=2, progress=False)
    pd.testing.assert_frame_equal(reproducible(parallel), reproducible(table))
