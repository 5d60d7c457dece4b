"""The output folder is the user's: a run touches only files a study declared, refuses others' folders, holds a
lock, keeps the cells that finish when one fails or an interrupt comes, and its workers die with it."""
from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from hocbf import ConfigError
from hocbf.cli import main
from hocbf.study import Study, parse_study, reproducible
from hocbf.study import folder, runner
from hocbf.study import results as results_io

#: two cells of well under a second, no training
SMALL = {
    "study": {"name": "small", "seed": 3},
    "system": {"name": "unicycle", "params": {"r": 0.1, "L": 0.1, "u": 1.0}},
    "barriers": [{"name": "circle", "params": {"center": [-1.2, -1.2], "radius": 0.5}, "K": [1.0, 6.0]}],
    "controller": {"name": "go-to-goal", "params": {"goal": [2.5, 2.5]}},
    "goal": {"center": [2.5, 2.5], "half_width": 0.25},
    "sampler": {"low": [-2.5, -2.5], "high": [-1.5, -1.5], "heading": "goal", "heading_std": 0.1},
    "integration": {"dt": 0.2, "steps": 20},
    "evaluation": {"starts": 3, "seed": 1, "methods": ["none", "nominal"]},
    "sweep": {"cells": [{"u": 0.6}, {"u": 0.8}]},
}


def small(**changes) -> Study:
    raw = copy.deepcopy(SMALL)
    for key, value in changes.items():
        raw[key] = {**raw.get(key, {}), **value}
    return Study(parse_study(raw, "small.toml"))


def snapshot(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def toml(raw: dict) -> str:
    """A study dict as TOML (the subset SMALL uses)."""
    def value(v):
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return json.dumps(v)
    lines = []
    for table, body in raw.items():
        for item in body if isinstance(body, list) else [body]:
            lines.append(f"[[{table}]]" if isinstance(body, list) else f"[{table}]")
            lines += [f"{k} = {value(v)}" for k, v in item.items()]
    return "\n".join(lines) + "\n"


# --- 1. only files this study wrote -------------------------------------------------------------------

@pytest.mark.parametrize("files", [
    {"results.csv": b"a,b\n1,2\n"},                                   # a table hocbf did not make
    {"trajectories/mine.npz": b"x", "notes.txt": b"keep me"},         # the user's own files
    {"study.json": json.dumps({"study": "other", "source": "other.toml"}).encode(),
     "results.parquet": b"PAR1 theirs"},                              # another study's results
])
def test_a_folder_hocbf_did_not_fill_is_refused_and_left_as_it_was(tmp_path, files):
    for name, data in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(data)
    before = snapshot(tmp_path)
    with pytest.raises(ConfigError, match="--overwrite"):
        small().run(tmp_path, progress=False)
    after = snapshot(tmp_path)
    after.pop(folder.LOCK, None)
    assert after == before


def test_overwrite_writes_there_and_keeps_the_foreign_files(tmp_path):
    (tmp_path / "notes.txt").write_text("keep me")
    (tmp_path / "study.json").write_text(json.dumps({"study": "other"}))
    table = small().run(tmp_path, progress=False, overwrite=True)
    assert (tmp_path / "notes.txt").read_text() == "keep me"
    assert results_io.read_manifest(tmp_path)["study"] == "small" and len(table) == 4
    assert "--overwrite" in subprocess.run([sys.executable, "-m", "hocbf.cli", "run", "--help"], capture_output=True,
                                           text=True).stdout


def test_a_fresh_run_deletes_the_figures_the_last_one_declared(tmp_path):
    study = small()
    study.run(tmp_path, progress=False)
    figure = tmp_path / "figures" / "safe-rate.png"
    figure.parent.mkdir()
    figure.write_bytes(b"png")
    results_io.record_figures(tmp_path, [figure])
    assert results_io.read_manifest(tmp_path)["figures"] == ["figures/safe-rate.png"]
    small().run(tmp_path, resume=True, progress=False)  # a resume keeps them, and their record
    assert figure.exists() and results_io.read_manifest(tmp_path)["figures"] == ["figures/safe-rate.png"]
    study.run(tmp_path, progress=False)
    assert not figure.exists() and results_io.read_manifest(tmp_path)["figures"] == []


def test_editing_only_the_description_still_resumes(tmp_path, monkeypatch):
    small().run(tmp_path, progress=False)
    calls = []
    monkeypatch.setattr(runner, "run_cell", lambda *a, **k: calls.append(a[1].name))
    edited = small(study={"description": "now with words"})
    assert edited.config.fingerprint != small().config.fingerprint
    assert len(edited.run(tmp_path, resume=True, progress=False)) == 4 and calls == []
    with pytest.raises(ConfigError, match="another configuration"):
        small(study={"seed": 4}).run(tmp_path, resume=True, progress=False)


# --- 2. names and paths ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["../../x", "a/b", "..", "", ".hidden", "x/../../y"])
def test_study_names_that_leave_the_output_root_are_refused(tmp_path, name, monkeypatch):
    monkeypatch.chdir(tmp_path)
    study = small(study={"name": name})
    with pytest.raises(ConfigError, match="study.name"):
        study.check()
    with pytest.raises(ConfigError, match="study.name"):
        study.run(progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_empty_out_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "s.toml"
    path.write_text(toml(SMALL))
    assert main(["run", str(path), "--out", "", "--no-progress"]) == 2
    assert "--out '' is empty" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


# --- 3. one run at a time -------------------------------------------------------------------------------

def test_a_second_run_is_refused_with_the_holders_pid(tmp_path):
    with folder.locked(tmp_path):
        with pytest.raises(ConfigError, match=rf"in use by another hocbf run \(pid {os.getpid()}\)"):
            small().run(tmp_path, progress=False)
    assert not (tmp_path / "results.csv").exists()
    assert len(small().run(tmp_path, progress=False)) == 4  # released


def test_the_lock_of_a_killed_run_is_released(tmp_path):
    code = ("import sys, time; from pathlib import Path; from hocbf.study import folder\n"
            "with folder.locked(Path(sys.argv[1])):\n    print('held', flush=True); time.sleep(60)")
    holder = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ConfigError, match=rf"pid {holder.pid}"):
            small().run(tmp_path, progress=False)
        holder.kill()
        holder.wait()
        assert len(small().run(tmp_path, progress=False)) == 4  # no stale lock
    finally:
        holder.kill()
        holder.wait()


# --- 4. cells that fail -------------------------------------------------------------------------------

def test_a_cell_that_cannot_build_fails_at_load_naming_the_cell_and_key(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(toml({**SMALL, "sweep": {"cells": [{"u": 0.6}, {"L": 0.0}]}}))
    with pytest.raises(ConfigError, match=r"sweep cell 'L=0' \(L = 0.0\): the real system fails: ZeroDivisionError"):
        Study.from_file(path)


def test_every_start_inside_the_obstacle_warns(tmp_path):
    path = tmp_path / "s.toml"
    raw = {**SMALL, "barriers": [{"name": "circle", "params": {"center": [-2.0, -2.0], "radius": 1.5},
                                  "K": [1.0, 6.0]}]}
    path.write_text(toml(raw))
    with pytest.warns(UserWarning, match="every one of the 3 evaluation starts is inside an obstacle"):
        Study.from_file(path)


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_a_cell_that_fails_at_run_time_is_recorded_and_the_others_finish(tmp_path, workers):
    study = small(sweep={"cells": [{"u": 0.6}, {"L": 0.0}, {"u": 0.8}]})  # not checked: L = 0 fails in the run
    with pytest.warns(UserWarning, match="cell 'L=0' failed: ZeroDivisionError"):
        table = study.run(tmp_path, workers=workers, progress=False)
    assert list(table["cell"]) == ["u=0.6", "u=0.6", "L=0", "L=0", "u=0.8", "u=0.8"]
    assert list(table["status"]) == ["ok", "ok", "failed", "failed", "ok", "ok"]
    failed = table[table["status"] == "failed"]
    assert failed["error"].str.startswith("ZeroDivisionError: float division by zero (at unicycle.py").all()
    assert failed["trajectories"].isna().all() and failed["safe_rate"].isna().all()
    assert (table.loc[table["status"] == "ok", "trajectories"] == 3).all()
    csv = pd.read_csv(tmp_path / "results.csv")
    assert list(csv["status"]) == list(table["status"])
    assert sorted(p.name for p in (tmp_path / "trajectories").iterdir()) == ["cell-000.npz", "cell-002.npz"]
    clean = small(sweep={"cells": [{"u": 0.6}, {"u": 0.8}]}).run(tmp_path / "clean", progress=False)
    ok = table[table["status"] == "ok"].reset_index(drop=True)
    assert (ok["L"] == 0.1).all()  # the nominal value where a cell leaves it
    pd.testing.assert_frame_equal(reproducible(ok)[list(reproducible(clean).columns)], reproducible(clean),
                                  check_dtype=False)


def test_cli_exits_1_when_a_cell_failed(tmp_path, capsys, monkeypatch):
    real = runner.run_cell

    def fail_second(config, cell, progress=False):
        if cell.index == 1:
            raise RuntimeError("boom")
        return real(config, cell, progress)

    monkeypatch.setattr(runner, "run_cell", fail_second)
    path = tmp_path / "s.toml"
    path.write_text(toml(SMALL))
    with pytest.warns(UserWarning, match="boom"):
        assert main(["run", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 1
    assert "1 cell(s) failed (u=0.8)" in capsys.readouterr().err


# --- 5. interrupts and the death of the driver -----------------------------------------------------------

def test_sigint_keeps_the_cell_that_finishes_while_shutting_down(tmp_path, monkeypatch):
    real, calls = runner.run_cell, []

    def interrupted_during_first(config, cell, progress=False):
        calls.append(cell.name)
        if cell.index == 0:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while the first cell runs
        return real(config, cell, progress)

    monkeypatch.setattr(runner, "run_cell", interrupted_during_first)
    # Python's own handler before the run, whatever this process inherited (a suite started in the background,
    # `pytest &` in a script, ignores SIGINT from the start): the run must put back exactly that one
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            small().run(tmp_path, progress=False)
        assert calls == ["u=0.6"]  # no new cell started ...
        assert list(results_io.read_results(tmp_path)["cell"].unique()) == ["u=0.6"]  # ... the running one was kept
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, before)


def _children(pid: int) -> list[int]:
    """The pids whose parent is ``pid`` (Linux /proc)."""
    kids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(entry.name))
    return kids


def _maps_torch(pid: int) -> bool:
    try:
        return "libtorch" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="parent-death signal: Linux")
def test_sigkill_of_the_driver_kills_its_workers_and_resource_tracker(tmp_path):
    raw = {**SMALL, "integration": {"dt": 0.01, "steps": 2_000_000, "stop_on_goal": False}, "evaluation": {"starts": 2, "methods": ["none"]},
           "sweep": {"cells": [{"u": 0.6}, {"u": 0.7}, {"u": 0.8}]}}
    path = tmp_path / "s.toml"
    path.write_text(toml(raw))
    log = open(tmp_path / "log", "w")
    driver = subprocess.Popen([sys.executable, "-m", "hocbf.cli", "run", str(path), "--out", str(tmp_path / "out"),
                               "--workers", "2", "--no-progress"], stdout=log, stderr=subprocess.STDOUT)
    kids: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while len(kids) < 3 or sum(_maps_torch(k) for k in kids) < 2:  # two workers and the resource tracker
            assert driver.poll() is None, (tmp_path / "log").read_text()
            assert time.monotonic() < deadline, f"the workers did not start: {kids}"
            time.sleep(0.2)
            kids = _children(driver.pid)
        time.sleep(2.0)  # torch is imported: the workers are past their initializer, into a cell of minutes
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait()
        deadline = time.monotonic() + 20  # a cell takes minutes: only a signal ends a worker this soon
        while any(_alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert [k for k in kids if _alive(k)] == [], "processes outlived the driver"
    finally:
        driver.kill()
        driver.wait()
        for k in kids:
            if _alive(k):
                os.kill(k, signal.SIGKILL)
        log.close()


@pytest.mark.slow
@pytest.mark.parametrize("workers", ["1", "2"])
def test_sigterm_is_handled_like_sigint(tmp_path, workers):
    raw = {**SMALL, "integration": {"dt": 0.01, "steps": 600}, "sweep": {"cells": [{"u": 0.6}, {"u": 0.7},
                                                                                   {"u": 0.8}]}}
    path = tmp_path / "s.toml"
    path.write_text(toml(raw))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "hocbf.cli", "run", str(path), "--out", str(out), "--no-progress",
                             "--workers", workers], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "results.parquet").exists():
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        text, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 130, text
    assert "SIGTERM: finishing the running cell" in text and "add --resume to continue" in text
    table = results_io.read_results(out)
    kept = list(table["cell"].unique())
    assert len(table) == 2 * len(kept) and (table["status"] == "ok").all()  # whole cells, none cut off
    if workers == "1":  # the running cell finished and was kept; the third never started
        assert kept in (["u=0.6"], ["u=0.6", "u=0.7"])
    else:  # both workers' cells finish (a third may already be queued to one)
        assert len(kept) >= 2


def _die(config, cell, progress=False):
    os._exit(3)  # a worker killed mid-cell (the OOM killer, kill -9)


def test_a_worker_that_dies_is_an_error_naming_the_cell():
    from hocbf.study.executors import LocalExecutor, WorkerDied

    config = small().config
    with pytest.raises(WorkerDied, match=r"while running cell 'u=0.6'.*--resume runs the rest"):
        list(LocalExecutor(2).run(_die, config, config.cells))
