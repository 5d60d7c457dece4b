"""`--executor ray`: a --quick sweep on a local Ray head (loopback, 2 CPUs) equals the local executor's table,
and ``--resume`` crosses executors both ways."""
from __future__ import annotations

import importlib.util
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hocbf import ConfigError
from hocbf.cli import main
from hocbf.study import Study, reproducible
from hocbf.study import results as results_io
from hocbf.study import runner
from hocbf.study.executors import LocalExecutor, RayExecutor

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason="ray is not installed: pip install -e '.[ray]' (the CI does)")

STUDY = """
[study]
name = "ray-sweep"
seed = 3

[system]
name = "unicycle"
params = { r = 0.1, L = 0.1, u = 1.0 }

[[barriers]]
name = "circle"
params = { center = [-1.2, -1.2], radius = 0.5 }
K = [1.0, 6.0]

[controller]
name = "go-to-goal"
params = { goal = [2.5, 2.5] }

[goal]
center = [2.5, 2.5]
half_width = 0.25

[sampler]
low = [-2.5, -2.5]
high = [-1.5, -1.5]
heading = "goal"
heading_std = 0.1

[integration]
dt = 0.2
steps = 200

[train]
hidden = [16, 16]

[evaluation]
starts = 8
seed = 1
tolerance = 0.01

[sweep]
cells = [{ u = 0.6 }, { L = 0.13 }, { u = 0.8 }, { r = 0.08 }]

[quick]
max_cells = 4
train = { trajectories = 2, rounds = 1, steps = 30, epochs = 1, min_steps = 5 }
evaluation = { starts = 3 }
integration = { steps = 40 }
"""
CELLS = ["u=0.6", "L=0.13", "u=0.8", "r=0.08"]
# Ray resolves 127.0.0.1 to the machine's network address unless it runs as a local-only cluster: the test keeps
# every Ray process and connection on loopback (set before Ray is imported, here and in the head). Token auth is
# off for this loopback-only head: else a ~/.ray/auth_token left by another Ray run switches the head to token
# mode while a driver that imported Ray before the fixture does not follow
LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "disabled"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def head() -> Iterator[str]:
    """A Ray head on 127.0.0.1 with 2 CPUs in a subprocess (``ray start --block``), stopped by its pid; the address."""
    saved = {k: os.environ.get(k) for k in LOOPBACK_ENV}
    os.environ.update(LOOPBACK_ENV)
    import ray
    import ray._private.ray_constants as ray_constants

    local_only, ray_constants.ENABLE_RAY_CLUSTER = ray_constants.ENABLE_RAY_CLUSTER, False  # if imported before
    temp = tempfile.mkdtemp(prefix="hocbf-ray-", dir="/tmp")  # short: Ray's socket paths must fit in 107 bytes
    port = free_port()
    log = open(Path(temp) / "head.log", "w+")
    cmd = [sys.executable, "-c", "from ray.scripts.scripts import main; main()", "start", "--head", "--block",
           f"--port={port}", "--node-ip-address=127.0.0.1", "--num-cpus=2", "--include-dashboard=false",
           "--disable-usage-stats", "--object-store-memory=100000000", f"--temp-dir={temp}"]
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **LOOPBACK_ENV})
    try:
        deadline = time.monotonic() + 60
        while "Ray runtime started" not in (Path(temp) / "head.log").read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the Ray head did not start:\n{(Path(temp) / 'head.log').read_text()[-3000:]}")
            time.sleep(0.2)
        yield f"127.0.0.1:{port}"
    finally:
        try:
            if ray.is_initialized():
                ray.shutdown()
        finally:
            proc.terminate()  # `ray start --block` stops the processes it started on SIGTERM
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        log.close()
        shutil.rmtree(temp, ignore_errors=True)
        ray_constants.ENABLE_RAY_CLUSTER = local_only
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@pytest.fixture(scope="module")
def study_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("study") / "ray-sweep.toml"
    path.write_text(STUDY)
    return path


@pytest.fixture(scope="module")
def local_table(study_file, tmp_path_factory) -> tuple[Path, pd.DataFrame]:
    out = tmp_path_factory.mktemp("local")
    assert main(["run", str(study_file), "--quick", "--executor", "local", "--out", str(out), "--no-progress"]) == 0
    return out, results_io.read_results(out)


class StopAfter(RayExecutor):
    """A Ray run that is interrupted (as by Ctrl-C) once ``n`` cells came back (``None``: never); records the cells it was given."""

    def __init__(self, n: int | None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.n, self.given = n, []

    def run(self, task, config, cells, progress=False, stop=None):
        self.given = [c.name for c in cells]
        outcomes = super().run(task, config, cells, progress, stop)
        try:
            for i, outcome in enumerate(outcomes):
                if i == self.n:
                    raise KeyboardInterrupt
                yield outcome
        finally:
            outcomes.close()


@pytest.mark.slow  # a local Ray head: about 40 s each
@needs_ray
def test_ray_sweep_equals_local(head, study_file, local_table, tmp_path, capsys):
    local_out, local = local_table
    assert list(local["cell"].unique()) == CELLS and len(local) == 4 * 6
    out = tmp_path / "ray"
    assert main(["run", str(study_file), "--quick", "--executor", "ray", "--address", head, "--out", str(out),
                 "--no-progress"]) == 0
    assert "ray-sweep: 4 cell(s) x 6 method(s)" in capsys.readouterr().out
    ray_table = results_io.read_results(out)
    pd.testing.assert_frame_equal(reproducible(ray_table), reproducible(local))
    pd.testing.assert_frame_equal(reproducible(pd.read_csv(out / "results.csv")),
                                  reproducible(pd.read_csv(local_out / "results.csv")))
    for i in range(4):  # the rollouts too, bit for bit
        a, b = results_io.load_trajectories(out, i), results_io.load_trajectories(local_out, i)
        assert set(a) == set(b) == set(local["method"])
        assert all(np.array_equal(a[m][k], b[m][k]) for m in a for k in a[m])
    assert not list(out.glob(".*.tmp"))


@pytest.mark.slow  # a local Ray head: about 40 s each
@needs_ray
def test_local_run_resumed_on_ray(head, study_file, local_table, tmp_path, monkeypatch):
    _, local = local_table
    real_run_cell = runner.run_cell

    def stop_at_third(config, cell, progress=False):
        if cell.index == 2:
            raise KeyboardInterrupt
        return real_run_cell(config, cell, progress)

    monkeypatch.setattr(runner, "run_cell", stop_at_third)
    with pytest.raises(KeyboardInterrupt):
        Study.from_file(study_file, quick=True).run(tmp_path, progress=False, executor=LocalExecutor(1))
    assert list(results_io.read_results(tmp_path)["cell"].unique()) == CELLS[:2]
    monkeypatch.setattr(runner, "run_cell", real_run_cell)

    ray_exec = StopAfter(None, address=head)
    resumed = Study.from_file(study_file, quick=True).run(tmp_path, resume=True, progress=False, executor=ray_exec)
    assert ray_exec.given == CELLS[2:]  # only the cells the local run had not finished
    pd.testing.assert_frame_equal(reproducible(resumed), reproducible(local))
    pd.testing.assert_frame_equal(reproducible(results_io.read_results(tmp_path)), reproducible(local))


@pytest.mark.slow  # a local Ray head: about 40 s each
@needs_ray
def test_ray_run_resumed_locally(head, study_file, local_table, tmp_path, monkeypatch):
    _, local = local_table
    ray_exec = StopAfter(1, address=head)
    with pytest.raises(KeyboardInterrupt):
        Study.from_file(study_file, quick=True).run(tmp_path, progress=False, executor=ray_exec)
    partial = results_io.read_results(tmp_path)
    assert len(partial["cell"].unique()) == 1  # the first cell back was written, the others cancelled
    import ray

    assert not ray.is_initialized()  # the interrupted run let go of the cluster

    real_run_cell, calls = runner.run_cell, []
    monkeypatch.setattr(runner, "run_cell", lambda config, cell, progress=False: (calls.append(cell.name),
                                                                                real_run_cell(config, cell))[1])
    assert main(["run", str(study_file), "--quick", "--resume", "--out", str(tmp_path), "--no-progress"]) == 0
    assert sorted(calls) == sorted(set(CELLS) - set(partial["cell"]))
    pd.testing.assert_frame_equal(reproducible(results_io.read_results(tmp_path)), reproducible(local))


@needs_ray
def test_unreachable_address_is_a_config_error(study_file, tmp_path, capsys):
    address = f"127.0.0.1:{free_port()}"  # nothing listens there
    assert main(["run", str(study_file), "--quick", "--executor", "ray", "--address", address,
                 "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"--address {address}: no Ray head answers there" in err and "ray start --head" in err


def test_missing_ray_names_the_extra(study_file, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ConfigError, match=r"pip install hocbf\[ray\]"):
        RayExecutor()
    assert main(["run", str(study_file), "--quick", "--executor", "ray", "--out", str(tmp_path)]) == 2
    assert "pip install hocbf[ray]" in capsys.readouterr().err
    assert not (tmp_path / "study.json").exists()  # refused before anything ran
