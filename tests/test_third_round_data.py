"""Nothing lost (issue 21): the lock is never followed, a manifest that lists no file deletes none, and `fit_log`
keeps every row of a log however many barriers share the buffer."""
from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import hocbf
from hocbf import ConfigError
from hocbf.study import folder
from hocbf.study import results as results_io

from test_output_folder import small, snapshot


# --- the lock --------------------------------------------------------------------------------------------

def _foreign_folder(tmp_path: Path) -> tuple[Path, Path]:
    out, victim = tmp_path / "d", tmp_path / "victim"
    out.mkdir()
    victim.write_text("the user's data\n")
    (out / "README").write_text("someone else's folder\n")
    return out, victim


@pytest.mark.parametrize("link", ["symlink", "hardlink"])
def test_a_linked_lock_is_refused_and_its_target_untouched(tmp_path, link):
    out, victim = _foreign_folder(tmp_path)
    (out / "README").unlink()  # even in a folder the run would accept
    if link == "symlink":
        os.symlink("../victim", out / folder.LOCK)
    else:
        os.link(victim, out / folder.LOCK)
    with pytest.raises(ConfigError, match="symbolic link|hard links"):
        small().run(out, progress=False)
    assert victim.read_text() == "the user's data\n"
    assert sorted(p.name for p in out.iterdir()) == [folder.LOCK]  # nothing written beside it


def test_a_symlinked_lock_in_a_refused_folder_truncates_nothing(tmp_path):
    out, victim = _foreign_folder(tmp_path)
    os.symlink("../victim", out / folder.LOCK)
    with pytest.raises(ConfigError, match="README"):  # refused for the foreign file, before the lock is touched
        small().run(out, progress=False)
    assert victim.read_text() == "the user's data\n"


def test_a_refused_folder_keeps_no_lock(tmp_path):
    out, _ = _foreign_folder(tmp_path)
    before = snapshot(out)
    with pytest.raises(ConfigError, match="README"):
        small().run(out, progress=False)
    assert snapshot(out) == before and not (out / folder.LOCK).exists()


def test_a_refusal_under_the_lock_removes_the_lock_it_created(tmp_path):
    with pytest.raises(ConfigError, match="refused"):
        with folder.locked(tmp_path):
            assert (tmp_path / folder.LOCK).read_text() == f"{os.getpid()}\n"
            raise ConfigError("refused")
    assert not (tmp_path / folder.LOCK).exists()
    (tmp_path / folder.LOCK).write_text("")  # a lock left by an earlier run stays
    with pytest.raises(ConfigError, match="refused"):
        with folder.locked(tmp_path):
            raise ConfigError("refused")
    assert (tmp_path / folder.LOCK).exists()


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_the_lock_follows_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        with folder.locked(tmp_path):
            mode = stat.S_IMODE((tmp_path / folder.LOCK).stat().st_mode)
    finally:
        os.umask(old)
    assert mode == 0o666 & ~umask


# --- a manifest that lists no file ----------------------------------------------------------------------

def _legacy_folder(tmp_path: Path) -> tuple[Path, dict[str, bytes]]:
    """An older run's folder (its manifest has no ``files``) holding the user's figures and trajectories."""
    small().run(tmp_path, progress=False)
    manifest = results_io.read_manifest(tmp_path)
    manifest.pop("files")
    manifest["figures"] = []
    (tmp_path / "study.json").write_text(json.dumps(manifest))
    for rel in ("figures/my-drawing.png", "trajectories/field-test.npz", "figures/sub/notes.txt"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"the user's " + rel.encode())
    return tmp_path, {k: v for k, v in snapshot(tmp_path).items()
                      if k.startswith(("figures/", "trajectories/field"))}


def test_a_manifest_without_files_deletes_none_of_the_users_files(tmp_path):
    out, users = _legacy_folder(tmp_path)
    with pytest.raises(ConfigError, match="my-drawing.png"):
        small().run(out, progress=False)
    after = snapshot(out)
    assert all(after.get(k) == v for k, v in users.items())


def test_overwrite_over_a_manifest_without_files_keeps_the_users_files(tmp_path):
    out, users = _legacy_folder(tmp_path)
    assert len(small().run(out, progress=False, overwrite=True)) == 4
    after = snapshot(out)
    assert all(after.get(k) == v for k, v in users.items())


@pytest.mark.parametrize("listed", [["figures/*"], ["trajectories/*"], ["../victim"], ["/etc/passwd"],
                                    ["figures/../README"], [""], ["."]])
def test_a_manifest_declares_only_plain_names(listed):
    mine = folder.declared({"study": "small", "files": listed, "figures": listed})
    assert mine == {"study.json", "results.csv", "results.parquet"}
    assert not folder._ours("figures/x.png", mine) and not folder._ours("trajectories/cell-000.npz", mine)


def test_only_hocbfs_own_probe_names_are_scratch():
    assert folder._ours(".write-test.ab_9cd12", set())
    assert not folder._ours(".write-test.my-notes.txt", set())


# --- fit_log keeps every row -----------------------------------------------------------------------------

def _two_barrier_log(rows: int = 900, runs: int = 3):
    from hocbf.learning.fit import Log

    rng = np.random.default_rng(0)
    run = np.repeat(np.arange(runs), rows // runs)
    t = np.concatenate([np.arange(rows // runs) * 0.1] * runs)
    log = Log(t, rng.normal(size=(len(run), 3)) + 2.0, rng.normal(size=(len(run), 1)), run)
    system = hocbf.make_system("unicycle")
    cbfs = [hocbf.HOCBF.exponential(hocbf.make_barrier("circle", center=c, radius=1.0), system, [1.0, 6.0])
            for c in ((0.0, 0.0), (4.0, 4.0))]
    return log, cbfs


@pytest.mark.parametrize("capacity", [10, 1000, 1_000_000])  # rows x barriers = ~1800
def test_log_buffer_keeps_every_row_of_every_barrier_whatever_the_capacity(capacity):
    from hocbf.learning import TrainConfig
    from hocbf.learning.fit import log_buffer

    log, cbfs = _two_barrier_log()
    buffer = log_buffer(log, cbfs, TrainConfig(capacity=capacity))
    alone = log_buffer(log, cbfs[:1], TrainConfig()).rows(0)
    assert len(alone["x"]) > 800
    for i in range(2):  # barrier 0's rows, oldest first, all there (a ring would have dropped them)
        np.testing.assert_array_equal(buffer.rows(i)["x"].numpy(), alone["x"].numpy())
    assert len(buffer) == buffer.capacity == 2 * len(alone["x"])  # sized from the log, not config.capacity
