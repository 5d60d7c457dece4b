"""The first hour on the command line: --version, clean help, a closed pipe, plain progress in a log,
`new-study`, `fit` saying how to use its output, and the README's main job showing the paper's point."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch

import hocbf
from hocbf.cli import main, parser
from hocbf.study import load_study

ROOT = Path(__file__).resolve().parents[1]
STUDIES = ROOT / "studies"


def test_version(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0 and capsys.readouterr().out.strip() == f"hocbf {hocbf.__version__}"


def test_help_is_plain_text():
    texts = [parser().format_help()]
    sub = next(a for a in parser()._actions if a.dest == "command")
    texts += [p.format_help() for p in sub.choices.values()]
    for text in texts:
        assert "``" not in text and ":func:" not in text and ":class:" not in text, text


def test_closed_pipe_is_quiet():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run(f"{sys.executable} -m hocbf.cli plugins | head -1", shell=True, capture_output=True,
                            text=True, env=env, cwd=ROOT)
    assert result.stdout.strip() == "systems:"
    assert "Traceback" not in result.stderr and "BrokenPipe" not in result.stderr, result.stderr


def test_progress_without_a_terminal_is_plain_lines(capsys):
    from hocbf.study.progress import progress_bar

    bar = progress_bar(3, "demo", "cell")
    for _ in range(3):
        bar.update()
    bar.close()
    inner = progress_bar(2, "cell-a", "rollout", inner=True)
    inner.update(), inner.close()
    err = capsys.readouterr().err
    assert err.splitlines()[0].startswith("demo: 1/3 cell(s) done") and len(err.splitlines()) == 3
    assert "\r" not in err and "\x1b" not in err and "cell-a" not in err


@pytest.mark.parametrize("system", ["unicycle", "double-integrator"])
def test_new_study_writes_a_study_that_loads(system, tmp_path, capsys):
    out = tmp_path / "mine.toml"
    assert main(["new-study", "--system", system, "--out", str(out)]) == 0
    text = out.read_text()
    cls = hocbf.registry.lookup("systems", system)
    assert f"State x: {cls.state_dim} entries" in text and text.count("#") > 8
    config = load_study(out)
    assert config.system.name == system and config.system.params == cls.defaults
    assert main(["new-study", "--system", system, "--out", str(out)]) == 2  # no silent overwrite
    assert "--force" in capsys.readouterr().err


def test_new_study_for_a_registered_user_system_lists_its_parameters(capsys):
    class Arm(hocbf.System):
        state_dim, control_dim = 2, 1
        defaults = {"inertia": 0.3, "damping": 0.05}

        def f(self, x, t):
            return torch.stack([x[:, 1], -self.damping / self.inertia * x[:, 1]], -1)

        def g(self, x, t):
            return torch.stack([torch.zeros_like(x[:, 0]), torch.ones_like(x[:, 0]) / self.inertia], -1)[..., None]

    hocbf.register("systems", "arm", Arm)
    try:
        assert main(["new-study", "--system", "arm"]) == 0
    finally:
        hocbf.registry.unregister("systems", "arm")
    text = capsys.readouterr().out
    assert "inertia = 0.3, damping = 0.05" in text and "State x: 2 entries" in text and 'name = "my-controller"' in text
    assert main(["new-study", "--system", "arn"]) == 2
    assert "'arm'" not in capsys.readouterr().err  # unregistered again: the error lists what is there


def test_pd_on_a_system_without_mass_says_what_to_do():
    class Pendulum(hocbf.System):
        state_dim, control_dim = 2, 1
        defaults = {"gravity": 9.81, "l": 1.0, "m": 1.0}

        def f(self, x, t):
            return x

        def g(self, x, t):
            return x[..., None]

    with pytest.raises(hocbf.ConfigError, match=r"'pd' reads the double integrator parameter 'mass'.*Controller plugin"):
        hocbf.make_controller("pd", system=Pendulum())


def test_fit_prints_python_that_uses_its_checkpoint(tmp_path, capsys):
    from hocbf.simulate import simulate
    from hocbf.study.scene import build_scene

    config = load_study(STUDIES / "experiment3.toml")
    scene = build_scene(config, config.cells[0])
    x0 = scene.train_sampler(3, torch.Generator().manual_seed(0))
    with torch.no_grad():
        traj = simulate(scene.real, scene.nominal_filter, x0, 0.2, 40, check_start=False)
    B, T = traj.x.shape[0], traj.x.shape[1] - 1  # one recording per start, the columns hocbf fit reads
    states = traj.x[:, :-1].reshape(B * T, 3).numpy()
    log = tmp_path / "log.csv"
    pd.DataFrame({"run": torch.arange(B).repeat_interleave(T).numpy(), "t": traj.t[:-1].repeat(B).numpy(),
                  **{f"x{j}": states[:, j] for j in range(3)}, "u0": traj.u[..., 0].reshape(-1).numpy()}
                 ).to_csv(log, index=False)
    out = tmp_path / "res.pt"
    assert main(["fit", str(log), "--study", str(STUDIES / "experiment3.toml"), "--out", str(out),
                 "--epochs", "1"]) == 0
    text = capsys.readouterr().out
    code = text.split("use it (Python):\n", 1)[1]
    code = "\n".join(line[4:] for line in code.splitlines())
    namespace: dict = {}
    exec(compile(code, "fit-usage", "exec"), namespace)  # the printed snippet runs as printed
    u = namespace["safety"](x0, torch.zeros(3, dtype=torch.float64))
    assert u.shape == (3, 1) and torch.isfinite(u).all()


@pytest.mark.slow
def test_main_job_shows_nominal_unsafe_and_learned_safe(tmp_path, capsys):
    """The README's first command: the learned filter is safer than the nominal one on the real robot."""
    assert main(["run", str(STUDIES / "experiment3.toml"), "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    out = capsys.readouterr().out
    table = pd.read_csv(tmp_path / "results.csv")
    rate = table.set_index("method")["safe_rate"]
    assert rate["nominal"] < rate["learned"] and rate["none"] < rate["learned"] and rate["learned"] >= 0.95
    assert (table.set_index("method")["min_h"] < 0)[["none", "nominal"]].all()  # every method met the obstacle
    assert f"figures: {tmp_path / 'figures'}" in out and (tmp_path / "figures" / "trajectories-u=0.7.png").exists()
