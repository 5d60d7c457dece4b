"""ReplayBuffer: ring capacity, seeded uniform sampling, per-barrier rows, npz/parquet files without pickle."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from hocbf import ConfigError, ShapeError
from hocbf.learning import ReplayBuffer


def _rows(n, r=2, start=0, n_state=3, m=1):
    k = np.arange(start, start + n, dtype=np.float64)
    return dict(x=np.stack([k] * n_state, 1), t=k, u=np.stack([k] * m, 1), targets=np.stack([k] * r, 1),
                h=k, barrier=0, trajectory=(k // 10).astype(np.int64),
                u_lower=np.zeros((n, r - 1, m)))


def test_ring_buffer_keeps_the_newest_rows():
    buf = ReplayBuffer(capacity=25, seed=0)
    buf.add(**_rows(20))
    buf.add(**_rows(20, start=20))
    assert len(buf) == 25
    np.testing.assert_array_equal(buf.rows()["t"].numpy(), np.arange(15, 40))
    buf.add(**_rows(60, start=40))  # more than the capacity at once
    np.testing.assert_array_equal(buf.rows()["t"].numpy(), np.arange(75, 100))


def test_sample_is_uniform_and_seeded():
    a, b = ReplayBuffer(100, seed=3), ReplayBuffer(100, seed=3)
    for buf in (a, b):
        buf.add(**_rows(100))
    sa, sb = a.sample(40), b.sample(40)
    assert torch.equal(sa["t"], sb["t"]) and len(set(sa["t"].tolist())) == 40  # no repeats when n <= len
    counts = np.bincount(np.concatenate([a.sample(50)["t"].numpy().astype(int) // 10 for _ in range(200)]),
                         minlength=10)
    assert counts.min() > 0.8 * counts.mean()  # every tenth of the buffer drawn about equally
    assert len(a.sample(150)["t"]) == 150  # with replacement past len


def test_rows_of_one_barrier_trim_to_its_order():
    buf = ReplayBuffer(100)
    buf.add(**{**_rows(5, r=1), "barrier": 0})
    buf.add(**{**_rows(5, r=3), "barrier": 1})
    assert buf.max_order == 3
    r0, r1 = buf.rows(0), buf.rows(1)
    assert r0["targets"].shape == (5, 1) and r0["u_lower"].shape == (5, 0, 1)
    assert r1["targets"].shape == (5, 3) and r1["u_lower"].shape == (5, 2, 1)
    assert not torch.isnan(r0["targets"]).any()


@pytest.mark.parametrize("suffix", [".npz", ".parquet"])
def test_save_load_round_trip(tmp_path, suffix):
    buf = ReplayBuffer(50, seed=7)
    buf.add(**_rows(30, r=2, m=2))
    buf.add(**{**_rows(30, r=3, start=30, m=2), "barrier": 1})  # wraps around, pads orders
    path = buf.save(tmp_path / f"buf{suffix}")
    back = ReplayBuffer.load(path)
    assert (back.capacity, back.seed, len(back)) == (50, 7, 50)
    for name, col in buf.rows().items():
        np.testing.assert_array_equal(back.rows()[name].numpy(), col.numpy(), err_msg=name)
    assert back.new_trajectory_ids(1)[0] == buf.new_trajectory_ids(1)[0]
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:  # a plain file: no pickled objects in it
            assert "x" in z.files


def test_errors_name_the_problem(tmp_path):
    buf = ReplayBuffer(10)
    with pytest.raises(ConfigError, match="empty"):
        buf.sample(1)
    buf.add(**_rows(3))
    with pytest.raises(ShapeError, match="x has 4 columns"):
        buf.add(**_rows(3, n_state=4))
    with pytest.raises(ConfigError, match=".npz or .parquet"):
        buf.save(tmp_path / "buf.pkl")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ConfigError, match="not a readable"):
        ReplayBuffer.load(tmp_path / "bad.npz")
    with pytest.raises(ConfigError, match="capacity"):
        ReplayBuffer(0)
