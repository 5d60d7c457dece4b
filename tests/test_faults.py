"""Faults during a study: SIGKILL mid-run then ``--resume`` loses and duplicates nothing; every results,
manifest, trajectory and checkpoint file is written atomically, so a crash while writing leaves the old one whole."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

import hocbf
from hocbf import HOCBF
from hocbf.study import Study, load_study, reproducible
from hocbf.study import results as results_io

#: 3 cells of about a second each; one of the methods trains a residual, so training is resumed too
STUDY = """
[study]
name = "faults"
seed = 5

[system]
name = "unicycle"
params = { r = 0.1, L = 0.1, u = 1.0 }

[[barriers]]
name = "circle"
params = { center = [-1.2, -1.2], radius = 0.4 }
K = [1.0, 6.0]

[controller]
name = "go-to-goal"
params = { goal = [2.5, 2.5] }

[goal]
center = [2.5, 2.5]
half_width = 0.25

[sampler]
low = [-2.5, -2.5]
high = [-1.9, -1.9]
heading = "goal"
heading_std = 0.1

[integration]
dt = 0.2
steps = 40

[train]
trajectories = 2
rounds = 1
epochs = 1
min_steps = 5
hidden = [8, 8]
steps = 30

[evaluation]
starts = 3
seed = 1
methods = ["none", "nominal", "learned-top", "oracle"]

[sweep]
cells = [{ u = 0.6 }, { u = 0.7 }, { L = 0.13 }]
"""
CELLS = ["u=0.6", "u=0.7", "L=0.13"]


def hocbf_run(study: Path, out: Path, *flags: str) -> subprocess.Popen:
    """``hocbf run STUDY --out OUT`` in a subprocess; its output goes to files beside ``OUT`` (no pipe to fill)."""
    log = out.parent / f"{out.name}{''.join(flags)}.log"
    with open(log, "w") as fh:
        return subprocess.Popen([sys.executable, "-m", "hocbf.cli", "run", str(study), "--out", str(out),
                                 "--no-progress", *flags], stdout=fh, stderr=subprocess.STDOUT, text=True)


def output(out: Path, *flags: str) -> str:
    return (out.parent / f"{out.name}{''.join(flags)}.log").read_text()


def finished_cells(out: Path, name: str = "results.parquet") -> list[str]:
    """The cells in ``OUT/results.parquet`` (what ``--resume`` goes by) or ``.csv`` right now; each is replaced
    atomically, so it always parses."""
    path = out / name
    if not path.exists():
        return []
    return list((pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path))["cell"].unique())


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_keeps_every_finished_cell(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(STUDY)
    out = tmp_path / "out"
    proc = hocbf_run(study, out)
    deadline = time.monotonic() + 120
    try:
        while len(finished_cells(out)) < 1:
            assert proc.poll() is None, output(out)
            assert time.monotonic() < deadline, "no cell finished in 2 minutes"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)  # no handler runs, no file is closed properly
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    before = pd.read_parquet(out / "results.parquet")  # what survived is whole: both files parse ...
    kept = list(before["cell"].unique())
    assert 1 <= len(kept) < len(CELLS), "the kill did not land mid-run"
    assert kept == CELLS[: len(kept)] and len(before) == 4 * len(kept)  # ... and hold whole cells only
    csv = finished_cells(out, "results.csv")  # written just before the Parquet: one cell ahead at most
    assert csv[: len(kept)] == kept and len(csv) - len(kept) in (0, 1)

    resumed = hocbf_run(study, out, "--resume")
    assert resumed.wait(timeout=300) == 0, output(out, "--resume")
    final = pd.read_parquet(out / "results.parquet")
    assert list(final["cell"].unique()) == CELLS
    assert not final.duplicated(["cell", "method"]).any() and len(final) == 4 * len(CELLS)
    # the finished cells were kept as they were (their timings too), not run again
    pd.testing.assert_frame_equal(final.iloc[: len(before)].reset_index(drop=True), before)
    csv = pd.read_csv(out / "results.csv")
    assert len(csv) == len(final) and list(csv["cell"]) == list(final["cell"])
    assert sorted(p.name for p in (out / "trajectories").iterdir()) == [f"cell-{i:03d}.npz" for i in range(len(CELLS))]

    # the same table as a run never interrupted (same seed), but for the timing columns
    uninterrupted = Study.from_file(study).run(tmp_path / "clean", progress=False)
    pd.testing.assert_frame_equal(reproducible(final), reproducible(uninterrupted), check_exact=True)


# --- atomic writes: a crash while writing leaves the previous file whole ---------------------------------

class Crash(Exception):
    """The stand-in for a process dying inside a write."""


@pytest.fixture
def finished(tmp_path):
    """An output folder after one finished cell: results, manifest, trajectories."""
    config = load_study(_write(tmp_path, STUDY.replace('"learned-top", ', "").replace(
        "cells = [{ u = 0.6 }, { u = 0.7 }, { L = 0.13 }]", "cells = [{ u = 0.6 }]")))
    out = tmp_path / "out"
    table = Study(config).run(out, progress=False)
    files = {name: (out / name).read_bytes() for name in ("results.csv", "results.parquet", "study.json")}
    files["trajectories/cell-000.npz"] = (out / "trajectories" / "cell-000.npz").read_bytes()
    return config, out, table, files


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(text)
    return path


def _unchanged(out: Path, files: dict[str, bytes]) -> None:
    for name, data in files.items():
        assert (out / name).read_bytes() == data, name
    assert not [p for p in out.rglob("*.tmp")], "a temporary file was left behind"


def test_crash_mid_write_of_the_results_leaves_the_old_table(finished, monkeypatch):
    config, out, table, files = finished
    bigger = pd.concat([table, table], ignore_index=True)
    real_to_csv = pd.DataFrame.to_csv

    def half_then_crash(self, fh, *args, **kwargs):
        text = real_to_csv(self, None, *args, **kwargs)
        fh.write(text[: len(text) // 2])
        fh.flush()
        raise Crash

    monkeypatch.setattr(pd.DataFrame, "to_csv", half_then_crash)
    with pytest.raises(Crash):
        results_io.write_results(bigger, out)
    _unchanged(out, files)
    pd.testing.assert_frame_equal(results_io.read_results(out), table)


def test_crash_before_the_rename_leaves_every_old_file(finished, monkeypatch):
    config, out, table, files = finished

    def no_rename(src, dst):
        raise Crash

    monkeypatch.setattr(os, "replace", no_rename)
    with pytest.raises(Crash):
        results_io.write_results(pd.concat([table, table]), out)
    with pytest.raises(Crash):
        results_io.write_manifest(out, config)
    with pytest.raises(Crash):
        results_io.save_trajectories(out, 0, {"none": {"x": np.zeros((2, 3))}})
    _unchanged(out, files)


def test_crash_between_the_two_result_files_resumes_cleanly(tmp_path, monkeypatch):
    """The run dies after the last cell's CSV is replaced, before its Parquet is: --resume goes by the Parquet,
    reruns that cell, and leaves the two files equal and equal to a run never interrupted."""
    config = load_study(_write(tmp_path, STUDY.replace('"learned-top", ', "").replace(
        "cells = [{ u = 0.6 }, { u = 0.7 }, { L = 0.13 }]", "cells = [{ u = 0.6 }, { u = 0.7 }]")))
    out, calls, real_replace = tmp_path / "out", [], os.replace

    def die_on_the_last_parquet(src, dst):
        calls.append(Path(dst).name)
        if calls.count("results.parquet") == 2:
            raise Crash
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", die_on_the_last_parquet)
    with pytest.raises(Crash):
        Study(config).run(out, progress=False)
    monkeypatch.setattr(os, "replace", real_replace)
    assert list(pd.read_csv(out / "results.csv")["cell"].unique()) == ["u=0.6", "u=0.7"]
    assert list(results_io.read_results(out)["cell"].unique()) == ["u=0.6"]
    again = Study(config).run(out, resume=True, progress=False)
    assert list(again["cell"].unique()) == ["u=0.6", "u=0.7"]
    csv = pd.read_csv(out / "results.csv")
    assert len(csv) == len(again) and np.array_equal(csv["min_h"].to_numpy(), again["min_h"].to_numpy())
    clean = Study(config).run(tmp_path / "clean", progress=False)
    pd.testing.assert_frame_equal(reproducible(again), reproducible(clean), check_exact=True)


def test_stale_temporary_file_from_a_killed_write_is_harmless(finished):
    config, out, table, files = finished
    (out / ".results.parquet.abc123.tmp").write_bytes(b"PAR1 half a file")  # what SIGKILL in a write leaves
    again = Study(config).run(out, resume=True, progress=False)
    pd.testing.assert_frame_equal(again, table)  # nothing rerun, the old rows as they were


def test_checkpoint_crash_mid_write_leaves_the_old_checkpoint(tmp_path, monkeypatch):
    from hocbf.learning import MLPResidual, load_residuals, save_residuals

    sys_ = hocbf.make_system("unicycle")
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), sys_, K=[1, 6])
    torch.manual_seed(0)
    old, new = MLPResidual.for_hocbf(cbf, hidden=(4,)), MLPResidual.for_hocbf(cbf, hidden=(4,))
    path = save_residuals(tmp_path / "res.pt", [old])
    data = path.read_bytes()
    real_save = torch.save

    def half_then_crash(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        with open(f, "r+b") as fh:
            fh.truncate(os.path.getsize(f) // 2)
        raise Crash

    monkeypatch.setattr(torch, "save", half_then_crash)
    with pytest.raises(Crash):
        save_residuals(path, [new])
    monkeypatch.setattr(torch, "save", real_save)
    monkeypatch.setattr(os, "replace", lambda src, dst: (_ for _ in ()).throw(Crash()))
    with pytest.raises(Crash):
        save_residuals(path, [new])
    assert path.read_bytes() == data and sorted(os.listdir(tmp_path)) == ["res.pt"]
    x = torch.randn(5, 3, dtype=torch.float64)
    t = torch.zeros(5, dtype=torch.float64)
    (loaded,) = load_residuals(path, [cbf])
    assert torch.equal(loaded(x, t).delta, old(x, t).delta)
