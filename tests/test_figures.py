"""Figures a reviewer accepts and a terminal that stays readable: TrueType (Type 42) fonts in the PDFs, the
h(t) axis says it is symlog, a window that diverging rollouts do not swallow (and says how many leave it), the
CLI table without ``<NA>`` and with the ``note`` column, warnings written above the progress bar."""
from __future__ import annotations

import copy
import io
import re
import shutil
import subprocess
import sys
import warnings
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hocbf.study import Study, format_table, parse_study
from hocbf.study import plots

from test_any_system import BOX_CIRCLE


@pytest.fixture(scope="module")
def box_circle_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    raw = copy.deepcopy(BOX_CIRCLE)
    raw["evaluation"]["starts"] = 2
    Study(parse_study(raw, "box-circle.toml")).run(out, progress=False)
    return out


def pdf_font_subtypes(path: Path) -> set[str]:
    """The ``/Subtype`` of every font the PDF embeds (``pdffonts`` where installed, else read from the file,
    its compressed streams too)."""
    if shutil.which("pdffonts"):
        lines = subprocess.run(["pdffonts", str(path)], capture_output=True, text=True, check=True).stdout
        return {line.split()[-6] if len(line.split()) >= 6 else "" for line in lines.splitlines()[2:]}
    data = path.read_bytes()
    chunks = [data]
    for stream in re.findall(rb"stream\r?\n(.*?)\r?\nendstream", data, re.S):
        try:
            chunks.append(zlib.decompress(stream))
        except zlib.error:
            pass
    found = set()
    for chunk in chunks:
        for obj in re.findall(rb"<<(?:[^<>]|<<[^<>]*>>)*?/Type\s*/Font(?:[^<>]|<<[^<>]*>>)*?>>", chunk, re.S):
            found |= {m.decode() for m in re.findall(rb"/Subtype\s*/(\w+)", obj)}
    return found


def test_pdfs_embed_truetype_fonts_not_type3(box_circle_run):
    written = plots.plot_run(box_circle_run, formats=("pdf",))
    assert written
    for path in written:
        subtypes = pdf_font_subtypes(path)
        assert subtypes, path  # text is drawn with fonts: the check saw them
        assert not any("Type3" in s or s == "Type" for s in subtypes), (path, subtypes)
        assert subtypes <= {"TrueType", "Type0", "CIDFontType2", "CID", "(CID", "Type"}, (path, subtypes)


def test_h_axis_says_symlog_and_the_legend_sits_below(box_circle_run, monkeypatch):
    seen = {}
    save = plots._save

    def record(fig, path, formats):
        seen[path.name] = fig
        return save(fig, path, formats)

    monkeypatch.setattr(plots, "_save", record)
    plots.plot_run(box_circle_run, formats=("png",))
    fig = seen["h-mass=1.2"]
    assert "symlog" in fig.axes[0].get_ylabel()
    legend = fig.legends[0]
    fig.canvas.draw()
    box, axes = legend.get_window_extent(), fig.axes[0].get_window_extent()
    assert box.y1 <= axes.y0  # below the panel: no gap beside a one-start plot
    # no line thinner than 1.3 pt, no dotted one thinner than 2 pt: the oracle's curve stays visible
    for line in fig.axes[0].get_lines():
        if line.get_label() in ("none", "nominal", "oracle"):
            assert line.get_linewidth() >= (2.0 if line.get_linestyle() not in ("-", "solid") else 1.3)


def test_one_cell_bar_chart_keeps_its_tick_label_level(box_circle_run, monkeypatch):
    seen = {}
    save = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, path, formats: (seen.setdefault(path.name, fig),
                                                                    save(fig, path, formats))[1])
    plots.plot_run(box_circle_run, formats=("png",))
    ax = seen["safe-rate"].axes[0]
    assert [t.get_rotation() for t in ax.get_xticklabels()] == [0.0]
    assert len(seen["safe-rate"].axes) == 1  # tolerance 0: the tolerant panel would repeat the strict one


def test_diverging_rollouts_do_not_swallow_the_scene(box_circle_run):
    config, _ = plots.load_run(box_circle_run)
    cell = config.cells[0]
    arrays = plots.trajectories_of(box_circle_run, cell)
    far = copy.deepcopy(arrays)
    far["none"]["x"][0, -5:, :2] = 1e4  # one rollout runs away
    xlim, ylim = plots._limits(config, far, [0, 1], cell)
    assert xlim[1] < 10 and ylim[1] < 10  # the box (+-3), the disc, the starts and goal stay readable
    assert xlim[0] <= -3 and xlim[1] >= 3  # the barriers' region is inside the window
    path = far["none"]["x"][0][:, :2]
    assert plots.leaves(path, xlim, ylim)


def test_cli_table_prints_dashes_not_na_and_the_note_column():
    table = pd.DataFrame({
        "cell": ["a", "a"], "method": ["nominal", "oracle"],
        "trajectories": pd.array([4, 0], dtype="Int64"), "unsafe": pd.array([1, pd.NA], dtype="Int64"),
        "safe_rate": [0.75, np.nan], "min_h": [-0.1, np.nan], "qp_infeasible": pd.array([0, pd.NA], dtype="Int64"),
        "trust": ["", ""], "train_seconds": [0.0, np.nan], "eval_seconds": [1.0, np.nan],
        "note": ["", "no model: plant 'mujoco-unicycle' has none"]})
    text = format_table(table)
    assert "<NA>" not in text and "nan" not in text.lower().replace("nominal", "")
    header, *rows = text.splitlines()
    assert header.split()[-1] == "note" and "no model" in rows[1]
    oracle = rows[1].split()
    assert oracle[oracle.index("oracle") + 1:oracle.index("oracle") + 4] == ["0", "-", "-"]


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_warnings_are_written_above_the_progress_bar(monkeypatch):
    from hocbf import cli
    from hocbf.study.progress import progress_bar

    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        previous = cli._one_line_warnings("run")
        try:
            bar = progress_bar(3, "demo", "cell", file=term)
            bar.update()
            warnings.warn("boom", UserWarning)
            bar.close()
        finally:
            warnings.formatwarning, warnings.showwarning = previous
    line = next(part for part in term.getvalue().split("\n") if "boom" in part)
    assert line.split("\r")[-1] == "hocbf run: warning: UserWarning: boom"  # its own line, not after the bar


def test_the_unicycle_env_is_made_by_id_in_a_fresh_process():
    pytest.importorskip("gymnasium")
    code = ("import gymnasium\n"
            "env = gymnasium.make('hocbf.envs:hocbf/Unicycle-v0')\n"
            "obs, _ = env.reset(seed=0)\n"
            "print(type(env.unwrapped).__name__, obs.shape)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[0] == "HocbfEnv"


def test_a_second_interrupt_says_it_stops_now(capsys):
    import os
    import signal

    from hocbf.study.interrupt import graceful_stop

    with pytest.raises(KeyboardInterrupt):
        with graceful_stop() as stop:
            os.kill(os.getpid(), signal.SIGINT)
            assert stop.wait(5)
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(100):  # the handler runs between bytecodes of this thread
                sum(range(1000))
    lines = capsys.readouterr().err.splitlines()
    assert lines[0].startswith("hocbf: SIGINT: finishing the running cell(s)")
    assert lines[1] == "hocbf: SIGINT again: stopping now; the cells finished so far are kept"


def test_coinciding_violation_markers_stay_visible(box_circle_run, tmp_path, monkeypatch):
    config, _ = plots.load_run(box_circle_run)
    cell = config.cells[0]
    arrays = copy.deepcopy(plots.trajectories_of(box_circle_run, cell))
    for method in ("nominal", "oracle"):  # both dip below zero where none does
        arrays[method]["h"] = arrays["none"]["h"].copy()
        arrays[method]["min_h"] = arrays["none"]["min_h"].copy()
        arrays[method]["steps"] = arrays["none"]["steps"].copy()
    seen = {}
    monkeypatch.setattr(plots, "_save", lambda fig, path, formats: seen.setdefault("fig", fig) and [])
    plots.plot_h(config, cell, arrays, tmp_path / "h", ("png",))
    marks = sorted((line for line in seen["fig"].axes[0].get_lines() if line.get_marker() == "X"),
                   key=lambda line: line.get_zorder())
    assert len(marks) == 3
    sizes = [line.get_markersize() for line in marks]
    assert sizes == sorted(sizes, reverse=True) and len(set(sizes)) == 3  # the one on top is the smallest


@pytest.mark.slow
def test_the_gif_is_large_with_one_panel_per_method(box_circle_run):
    from PIL import Image

    from hocbf.study.animate import animate_run

    (path,) = animate_run(box_circle_run)
    with Image.open(path) as gif:
        width, height = gif.size
        frames = gif.n_frames
    assert width >= 900 and height >= 350 and frames > 10  # 448 x 496 with six paths in one panel before


def test_coinciding_safe_rate_markers_shrink_in_turn(tmp_path, monkeypatch):
    raw = copy.deepcopy(BOX_CIRCLE)
    raw["sweep"] = {"cells": [{"name": "m=1.2", "mass": 1.2}, {"name": "m=1.4", "mass": 1.4}]}
    config = parse_study(raw, "box-circle.toml")
    table = pd.DataFrame([{"cell": c, "method": m, "mass": v, "safe_rate": 1.0, "safe_rate_tol": 1.0}
                          for c, v in (("m=1.2", 1.2), ("m=1.4", 1.4)) for m in ("none", "nominal", "oracle")])
    seen = {}
    monkeypatch.setattr(plots, "_save", lambda fig, path, formats: seen.setdefault("fig", fig) and [])
    plots.plot_safe_rate(config, table, tmp_path / "safe-rate", ("png",))
    lines = sorted((line for line in seen["fig"].axes[0].get_lines() if line.get_label() in table["method"].values),
                   key=lambda line: line.get_zorder())
    sizes = [line.get_markersize() for line in lines]
    assert len(sizes) == 3 and sizes == sorted(sizes, reverse=True) and len(set(sizes)) == 3
