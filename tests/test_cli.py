"""The ``hocbf`` command line: plugins, run, plot and errors."""
from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import pytest

from hocbf.cli import main
from hocbf.study import Study, parse_study

STUDIES = Path(__file__).resolve().parents[1] / "studies"


def test_plugins_lists_builtins_with_origins(capsys):
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    for group in ("systems:", "barriers:", "controllers:", "solvers:", "class_k:", "residuals:"):
        assert group in out
    lines = {line.split()[0]: line for line in out.splitlines() if line.startswith("  ") and line.split()}
    for name, where in [("unicycle", "hocbf_plugins.unicycle:Unicycle"), ("circle", "hocbf_plugins.circle:Circle"),
                        ("moving-circle", "hocbf_plugins.moving_circle:MovingCircle"),
                        ("go-to-goal", "hocbf_plugins.goal_controllers:GoToGoal"),
                        ("closed-form", "hocbf_plugins.closed_form:ClosedFormQP"), ("linear", "hocbf.class_k:Linear")]:
        assert name in lines and where in lines[name] and "hocbf 0.1.0" in lines[name]


def test_plugins_shows_programmatic_registrations(capsys):
    import hocbf
    from hocbf.registry import unregister

    class Mine(hocbf.Barrier):
        def h(self, x, t):
            return x[:, 0]

    hocbf.register("barriers", "mine", Mine)
    try:
        main(["plugins"])
        out = capsys.readouterr().out
        assert "mine" in out and "register()" in out
    finally:
        unregister("barriers", "mine")


def test_console_script_is_installed():
    result = subprocess.run([sys.executable, "-m", "hocbf.cli", "plugins"], capture_output=True, text=True, check=True)
    assert "unicycle" in result.stdout


def test_run_error_is_one_line_naming_the_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((STUDIES / "experiment1.toml").read_text().replace("steps = 1000", "steps = 1000\nstpes = 1"))
    assert main(["run", str(bad), "--quick", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "integration.stpes" in err and "Traceback" not in err


def test_missing_study_file(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_plot_writes_png_and_pdf(tmp_path, capsys):
    raw = parse_study.__globals__["tomllib"].loads((STUDIES / "experiment3.toml").read_text())
    raw = copy.deepcopy(raw)
    raw["integration"]["steps"] = 30
    raw["evaluation"].update(starts=3, methods=["none", "nominal", "oracle"])
    Study(parse_study(raw, "exp3-small")).run(tmp_path, progress=False)
    assert main(["plot", str(tmp_path)]) == 0
    figures = tmp_path / "figures"
    names = {p.name for p in figures.iterdir()}
    assert {"trajectories-u=0.7.png", "trajectories-u=0.7.pdf", "h-u=0.7.png", "h-u=0.7.pdf",
            "safe-rate.png", "safe-rate.pdf"} <= names
    assert all((figures / n).stat().st_size > 1000 for n in names)


def test_plot_without_a_run(tmp_path, capsys):
    assert main(["plot", str(tmp_path)]) == 2
    assert "no finished run" in capsys.readouterr().err


def test_fit_requires_a_study(capsys):
    with pytest.raises(SystemExit):
        main(["fit", "log.csv"])


def test_fit_a_log_with_a_study(tmp_path, capsys):
    import pandas as pd
    import torch

    from hocbf.simulate import simulate
    from hocbf.study import load_study
    from hocbf.study.scene import build_scene

    config = load_study(STUDIES / "experiment3.toml")
    scene = build_scene(config, config.cells[0])
    x0 = scene.train_sampler(3, torch.Generator().manual_seed(0))
    with torch.no_grad():
        traj = simulate(scene.real, scene.nominal_filter, x0, 0.2, 60, check_start=False)
    frames = []
    for i in range(3):
        frame = pd.DataFrame(traj.x[i, :-1].numpy(), columns=["x0", "x1", "x2"])
        frame.insert(0, "t", traj.t[:-1].numpy())
        frame["u0"], frame["run"] = traj.u[i, :, 0].numpy(), i
        frames.append(frame)
    log = tmp_path / "log.csv"
    pd.concat(frames).to_csv(log, index=False)
    out = tmp_path / "res.pt"
    code = main(["fit", str(log), "--study", str(STUDIES / "experiment3.toml"), "--out", str(out), "--epochs", "1"])
    assert code == 0, capsys.readouterr().err
    assert out.exists() and str(out) in capsys.readouterr().out


def test_fit_names_a_bad_cell(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "log.csv"), "--study", str(STUDIES / "experiment1.toml"),
                 "--cell", "nope"]) == 2
    assert "no sweep cell 'nope'" in capsys.readouterr().err


def test_warnings_print_one_line_without_source(capsys):
    import warnings

    import hocbf.cli as cli

    saved = warnings.formatwarning
    try:
        cli._one_line_warnings("run")
        text = warnings.formatwarning("5 held-out scores are too few", UserWarning, "margin.py", 176, "eps = ...")
    finally:
        warnings.formatwarning = saved
    assert text == "hocbf run: warning: UserWarning: 5 held-out scores are too few\n"
