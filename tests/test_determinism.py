"""Determinism: the same study and seed give the same table and rollouts, bit for bit (timings aside)."""
from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from hocbf.study import Study, reproducible
from hocbf.study import results as results_io

STUDIES = Path(__file__).resolve().parents[1] / "studies"


def quick_run(out: Path):
    """experiment 3 (the moving obstacle) under --quick, every method, learned ones included."""
    return Study.from_file(STUDIES / "experiment3.toml", quick=True).run(out, progress=False)


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    out = tmp_path_factory.mktemp("first")
    return out, quick_run(out)


@pytest.mark.slow
def test_same_study_and_seed_give_the_same_table_bit_for_bit(first, tmp_path):
    out1, table1 = first
    # whatever ran before must not matter: other global seeds, another thread count, used random streams
    threads = torch.get_num_threads()
    torch.manual_seed(12345), np.random.seed(6789), random.seed(42)
    torch.rand(100), np.random.rand(100)
    torch.set_num_threads(2)
    try:
        table2 = quick_run(tmp_path)
    finally:
        torch.set_num_threads(threads)
    assert table1["method"].str.startswith("learned").any() and table1["residual_rmse"].notna().any()
    a, b = reproducible(table1), reproducible(table2)
    assert list(a.columns) == list(b.columns) and "train_seconds" not in a.columns
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    for col in a.columns:  # bit for bit: NaN where NaN, the same float64 bits elsewhere
        x, y = a[col].to_numpy(), b[col].to_numpy()
        if x.dtype.kind == "f":
            assert np.array_equal(x.view(np.int64), y.view(np.int64)), col
        else:
            assert np.array_equal(x, y), col
    # the files too: the CSV text without the timing columns, and every rollout array
    csv1, csv2 = (reproducible(pd.read_csv(o / "results.csv")).to_csv(index=False) for o in (out1, tmp_path))
    assert csv1 == csv2
    for cell in range(len(table1["cell"].unique())):
        r1, r2 = results_io.load_trajectories(out1, cell), results_io.load_trajectories(tmp_path, cell)
        assert r1.keys() == r2.keys() and r1
        for method in r1:
            for key in r1[method]:
                assert np.array_equal(r1[method][key], r2[method][key]), (cell, method, key)


@pytest.mark.slow
def test_a_different_seed_changes_the_table(first, tmp_path):
    """The seed is not ignored: another study seed gives other training, so another learned row."""
    _, table1 = first
    text = (STUDIES / "experiment3.toml").read_text().replace("seed = 0", "seed = 1", 1)
    path = tmp_path / "experiment3-seed1.toml"
    path.write_text(text)
    other = Study.from_file(path, quick=True).run(tmp_path / "out", progress=False)
    learned = table1["method"] == "learned"
    assert not np.array_equal(other.loc[learned, "residual_rmse"].to_numpy(),
                              table1.loc[learned, "residual_rmse"].to_numpy())
    same = ~table1["method"].str.startswith("learned")  # the methods without training do not use the seed
    pd.testing.assert_frame_equal(reproducible(other[same]), reproducible(table1[same]))
