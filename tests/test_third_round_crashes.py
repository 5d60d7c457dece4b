"""Crashes that became named errors or right answers (issue 21): a pinned input box, a full disk, train-policy and
new-study output paths, a dead worker, figures recorded when plot fails."""
from __future__ import annotations

import pytest
import torch

import hocbf
from hocbf import HOCBF, SafetyFilter


# --- a pinned input box (lb = ub) -----------------------------------------------------------------------

@pytest.mark.parametrize("system, bounds, x", [
    ("unicycle", ((0.3,), (0.3,)), [[1.0, 0.9, 0.3], [-1, -1, 0.1], [0.6, 0.0, 3.1]]),
    ("double-integrator", ((0.3, -1.0), (0.3, 1.0)), [[1.0, 0.9, 0.3, 0], [-1, -1, 0.1, 0], [0.6, 0, -3, 0]]),
    ("double-integrator", ((-0.2, 0.4), (-0.2, 0.4)), [[1.0, 0.9, 0.3, 0], [-1, -1, 0.1, 0], [0.6, 0, -3, 0]]),
])
@pytest.mark.parametrize("fast", [True, False])
def test_a_pinned_input_box_with_two_rows_is_solved_by_the_default_solver(system, bounds, x, fast):
    plant = hocbf.make_system(system, control_bounds=bounds)
    cbfs = [HOCBF.exponential(hocbf.make_barrier("circle", center=c, radius=0.5), plant, [1.0, 6.0])
            for c in ((0.0, 0.0), (2.0, 2.0))]
    x = torch.tensor(x, dtype=torch.float64)
    t = torch.zeros(len(x), dtype=torch.float64)
    out = SafetyFilter(plant, cbfs, hocbf.make_controller("go-to-goal", system=plant), fast=fast).filter(x, t)
    lb, ub = (torch.tensor(v, dtype=torch.float64) for v in bounds)
    assert bool(((out.u >= lb) & (out.u <= ub)).all())
    pinned = lb == ub
    assert torch.equal(out.u[:, pinned], lb[pinned].expand(len(x), -1))
    pytest.importorskip("daqp")
    ref = SafetyFilter(plant, cbfs, hocbf.make_controller("go-to-goal", system=plant), solver="daqp",
                       fast=False).filter(x, t)
    torch.testing.assert_close(out.u, ref.u, rtol=0, atol=1e-9)
    assert out.status.tolist() == ref.status.tolist()


# --- a dead worker ------------------------------------------------------------------------------------------

def _die_on_the_second(config, cell, progress=False):
    """Cell 0 finishes; cell 1 kills its worker, as the OOM killer or ``os._exit`` in a plugin would. (Cell 0 used
    to sleep 4 s and expect the broken pool to stop it: it lost that race whenever the second worker took longer
    to spawn, about one run in four.)"""
    import os

    if cell.index == 1:
        os._exit(3)
    return cell.index


def test_a_dead_worker_is_blamed_on_its_own_cell():
    from hocbf.study.executors import LocalExecutor, WorkerDied

    from test_output_folder import small

    config = small().config
    assert [c.name for c in config.cells] == ["u=0.6", "u=0.8"]
    done = []
    with pytest.raises(WorkerDied, match=r"while running cell 'u=0.8';") as info:
        for result in LocalExecutor(2).run(_die_on_the_second, config, config.cells):
            done.append(result)
    assert "u=0.6" not in str(info.value)  # the finished cell is not blamed
    assert done in ([], [0])  # cell 0's result came before the error, or the broken pool took it


# --- a full disk --------------------------------------------------------------------------------------------

def _study_file(tmp_path):
    from test_output_folder import SMALL, toml

    path = tmp_path / "small.toml"
    path.write_text(toml(SMALL))
    return path


def _full_disk_on(monkeypatch, fragment: str, module=None):
    """Every `atomic_write` of a path containing ``fragment`` fails as a full disk does, mid-write."""
    import errno

    from hocbf.study import results

    real = results.atomic_write

    def write(path, fn, binary=True):
        if fragment in str(path):
            def full(fh):
                fh.write(b"partial" if binary else "partial")
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(path, full, binary)
        return real(path, fn, binary)

    monkeypatch.setattr(results, "atomic_write", write)


def _scratch(out):
    return sorted(p.name for p in out.rglob("*") if p.name.endswith(".tmp"))


def test_a_full_disk_in_run_and_resume_names_the_file_and_keeps_the_finished_cells(tmp_path, monkeypatch, capsys):
    from hocbf.cli import main
    from hocbf.study import results

    study, out = _study_file(tmp_path), tmp_path / "out"
    _full_disk_on(monkeypatch, "cell-001.npz")
    assert main(["run", str(study), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"no space left to write {out / 'trajectories' / 'cell-001.npz'} (" in err and " MiB free on " in err
    assert list(results.read_results(out)["cell"].unique()) == ["u=0.6"] and not _scratch(out)
    before = (out / "results.csv").read_bytes()
    _full_disk_on(monkeypatch, "results.csv")  # and now the table itself: the last good one is kept
    monkeypatch.undo()
    _full_disk_on(monkeypatch, "results.csv")
    assert main(["run", str(study), "--out", str(out), "--resume", "--no-progress"]) == 2
    assert f"no space left to write {out / 'results.csv'}" in capsys.readouterr().err
    assert (out / "results.csv").read_bytes() == before and not _scratch(out)
    monkeypatch.undo()
    assert main(["run", str(study), "--out", str(out), "--resume", "--no-progress"]) == 0
    assert list(results.read_results(out)["cell"]) == ["u=0.6"] * 2 + ["u=0.8"] * 2


@pytest.mark.slow
def test_a_full_disk_in_plot_names_the_figure_and_records_those_written(tmp_path, monkeypatch, capsys):
    from hocbf.cli import main
    from hocbf.study import results

    from test_output_folder import small

    out = tmp_path / "out"
    small().run(out, progress=False)
    _full_disk_on(monkeypatch, "safe-rate.pdf")
    assert main(["plot", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"no space left to write {out / 'figures' / 'safe-rate.pdf'}" in err
    figures = results.read_manifest(out)["figures"]
    on_disk = sorted(p.relative_to(out).as_posix() for p in (out / "figures").iterdir())
    assert figures == on_disk and "figures/safe-rate.png" in figures and not _scratch(out)
    monkeypatch.undo()
    small().run(out, progress=False)  # not refused as foreign files: deleted as the run's own
    assert not list((out / "figures").iterdir()) if (out / "figures").exists() else True


@pytest.mark.slow
def test_animated_gifs_are_recorded_so_the_next_run_takes_the_folder(tmp_path, capsys):
    pytest.importorskip("PIL")
    from hocbf.cli import main
    from hocbf.study import results

    from test_output_folder import small

    out = tmp_path / "out"
    small().run(out, progress=False)
    assert main(["plot", str(out), "--animate", "--format", "png"]) == 0
    figures = results.read_manifest(out)["figures"]
    gifs = [f for f in figures if f.endswith(".gif")]
    assert len(gifs) == 2 and all((out / f).is_file() for f in gifs)
    small().run(out, progress=False)  # a fresh run: the GIFs are the last run's figures, deleted
    assert not any((out / f).exists() for f in figures)


# --- train-policy and new-study output paths -----------------------------------------------------------------

def test_train_policy_out_is_resolved_before_training(tmp_path):
    pytest.importorskip("sb3_contrib")
    from hocbf import ConfigError
    from hocbf.envs.train import policy_path

    (tmp_path / "dir").mkdir()
    (tmp_path / "file").write_text("")
    assert policy_path(tmp_path / "NAME") == tmp_path / "NAME.zip"
    assert policy_path(tmp_path / "dir") == tmp_path / "dir" / "policy.zip"
    assert policy_path(f"{tmp_path}/new/") == tmp_path / "new" / "policy.zip"
    assert policy_path(tmp_path / "a" / "b.zip") == tmp_path / "a" / "b.zip"
    (tmp_path / "dir" / "policy.zip").mkdir()
    for bad, match in ((tmp_path / "dir", "is a folder"), (tmp_path / "file" / "x.zip", "is a file"), ("", "empty")):
        with pytest.raises(ConfigError, match=match):
            policy_path(bad)


def test_train_policy_to_a_name_without_zip_saves_there_and_loads(tmp_path, capsys):
    pytest.importorskip("sb3_contrib")
    from hocbf.cli import main

    assert main(["train-policy", "studies/experiment1.toml", "--out", str(tmp_path / "NAME"), "--steps", "64",
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "NAME.zip").is_file() and f"{tmp_path / 'NAME.zip'}: deterministic" in out
    assert main(["train-policy", "studies/experiment1.toml", "--out", str(tmp_path / "NAME.zip" / "x"),
                 "--steps", "64", "--no-progress"]) == 2  # refused before training: no steps spent
    assert "is a file" in capsys.readouterr().err


def test_new_study_out_paths_are_named_errors_or_written(tmp_path, capsys, monkeypatch):
    from hocbf.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "d").mkdir()
    (tmp_path / "f").write_text("")
    for args, match in ((["--out", "d", "--force"], "d is a folder"), (["--out", "d"], "d is a folder"),
                        (["--out", "f/x.toml"], "f is a file")):
        assert main(["new-study", "--system", "unicycle", *args]) == 2
        assert match in capsys.readouterr().err
    assert main(["new-study", "--system", "unicycle", "--out", "missing/dir/x.toml"]) == 0
    assert (tmp_path / "missing" / "dir" / "x.toml").read_text().startswith("#")
    assert main(["new-study", "--system", "unicycle", "--out", "missing/dir/x.toml"]) == 2
    assert main(["new-study", "--system", "unicycle", "--out", "missing/dir/x.toml", "--force"]) == 0
