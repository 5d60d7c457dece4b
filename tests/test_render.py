"""`hocbf render`: frames replay the stored states (the MuJoCo robot posed where it was, the obstacle where it was
then, inside the camera's window), a PNG strip and a GIF are written, a run on a model plant is drawn by
matplotlib, a machine without OpenGL skips cleanly, and bad arguments name what is wrong."""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hocbf import ConfigError
from hocbf.cli import main
from hocbf.study import Study, parse_study
from hocbf.study import render_gl
from hocbf.study.render import render_run

STUDIES = Path(__file__).resolve().parents[1] / "studies"
pytestmark = pytest.mark.filterwarnings("ignore::hocbf.learning.margin.CoverageWarning")


def small_run(study_file: str, out: Path) -> Path:
    """The untrained methods of a shipped study, 3 starts, 60 steps (seconds)."""
    raw = tomllib.loads((STUDIES / study_file).read_text())
    raw["evaluation"]["methods"] = ["none", "nominal"]
    raw["quick"] = {"max_cells": 1, "evaluation": {"starts": 3}, "integration": {"steps": 60}}
    Study(parse_study(raw, study_file, quick=True)).run(out, progress=False)
    return out


@pytest.fixture(scope="module")
def mujoco_run(tmp_path_factory):
    pytest.importorskip("mujoco")
    return small_run("mujoco-moving.toml", tmp_path_factory.mktemp("mujoco") / "run")


@pytest.fixture
def gl(mujoco_run):
    try:
        return render_gl.gl_backend()
    except render_gl.NoGLError as exc:
        pytest.skip(str(exc))


def test_posed_replays_the_stored_pose_and_the_obstacle_at_that_time():
    pytest.importorskip("mujoco")
    from hocbf_plugins.mujoco_unicycle import MujocoUnicycle

    plant = MujocoUnicycle(obstacles=[{"center": [-2.0, 0.0], "radius": 0.5, "velocity": [0.06, 0.0]}])
    data = plant.posed([0.4, -1.2, 2.5], 10.0)
    chassis = plant.mj_model.body("chassis").id
    assert data.xpos[chassis].tolist() == pytest.approx([0.4, -1.2, 0.1])
    heading = data.xmat[chassis].reshape(3, 3)[:, 0]  # the body's x axis in the world
    assert math.atan2(heading[1], heading[0]) == pytest.approx(2.5)
    assert data.mocap_pos[0, :2].tolist() == pytest.approx([-2.0 + 0.06 * 10.0, 0.0])


def test_a_mujoco_frame_shows_the_obstacle_where_it_was_inside_the_window(mujoco_run, gl):
    from hocbf.study.plots import load_run, trajectories_of
    from hocbf.study.render import Recorded, _window
    from hocbf.study.render_mujoco import MujocoFrames
    from hocbf.study.scene import build_scene

    config, _ = load_run(mujoco_run)
    cell = config.cells[0]
    arrays = trajectories_of(mujoco_run, cell)
    a = arrays["nominal"]
    roll = Recorded("nominal", a["x"][0].astype(float), a["h"][0].min(-1), int(a["steps"][0]))
    xlim, ylim = _window(config, arrays, [roll])
    frames = MujocoFrames(build_scene(config, cell).plant, config, [roll], xlim, ylim, 200)
    t = 50.0  # the obstacle has moved 3 to the right: from (-2, 0) to (1, 0)
    image = frames(roll.upto(10), t, "nominal").astype(int)

    def pixel(x: float, y: float) -> np.ndarray:
        col = (x - xlim[0]) / (xlim[1] - xlim[0]) * 200
        row = (ylim[1] - y) / (ylim[1] - ylim[0]) * 200
        return image[int(row), int(col)]

    def yellow(p: np.ndarray) -> bool:
        # the figures' obstacle colour, lit: red and green high, blue far below them (the floor is grey, r ≈ g ≈ b)
        return p[0] > 150 and p[1] > 150 and p[0] - p[2] > 80

    assert yellow(pixel(1.0, 0.0)) and yellow(pixel(1.0, 0.35))
    assert not yellow(pixel(-2.0, 0.0)) and not yellow(pixel(1.0, 0.7))  # not where it was at t = 0; its edge
    assert image.shape == (200, 200, 3)


def test_render_writes_a_png_strip_and_a_gif(mujoco_run, gl, tmp_path):
    from PIL import Image

    png = render_run(mujoco_run, start=1, methods=["none", "nominal"], frames=4)
    assert png == mujoco_run / "figures" / "render-u=0.7-start1.png"
    with Image.open(png) as im:
        assert im.width > 1.5 * im.height  # 4 frames side by side, 2 method rows
    gif = render_run(mujoco_run, fmt="gif", frames=5, path=tmp_path / "a.gif")
    with Image.open(gif) as im:
        assert im.n_frames == 5
        im.seek(0)
        first = np.asarray(im.convert("RGB")).astype(int)
        im.seek(4)
        last = np.asarray(im.convert("RGB")).astype(int)
    assert np.abs(first - last).sum() > 1000  # the robot and the obstacle moved
    assert str(png.relative_to(mujoco_run)) in (mujoco_run / "study.json").read_text()  # a fresh run deletes it


def test_a_model_plant_run_is_drawn_by_matplotlib_without_gl(tmp_path, monkeypatch):
    out = small_run("experiment3.toml", tmp_path / "run")
    monkeypatch.setattr(render_gl, "gl_backend", lambda: pytest.fail("a model plant needs no OpenGL"))
    path = render_run(out, fmt="png", frames=3)
    from PIL import Image

    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB")).astype(int)
    assert rgb.shape[1] > rgb.shape[0]
    assert ((rgb[..., 0] > 200) & (rgb[..., 1] > 200) & (rgb[..., 2] < 140)).sum() > 500  # the obstacle


def test_without_gl_render_says_so_and_exits_0(mujoco_run, monkeypatch, capsys):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(render_gl, "_probe", lambda backend: f"no {backend} here")
    render_gl.gl_backend.cache_clear()
    try:
        assert main(["render", str(mujoco_run)]) == 0
    finally:
        render_gl.gl_backend.cache_clear()
    err = capsys.readouterr().err
    assert "skipped" in err and "MUJOCO_GL=egl: no egl here" in err and "libosmesa6" in err


@pytest.mark.parametrize("kwargs, words", [
    ({"start": 3}, r"--start 3: the run has starts 0 to 2"),
    ({"methods": ["learned"]}, r"--method learned: no stored rollouts.*\['none', 'nominal'\]"),
    ({"cell": "u=9"}, r"no sweep cell 'u=9'; the cells are \['u=0.7'\]"),
    ({"fmt": "mp4"}, r"--format 'mp4'"),
    ({"fmt": "gif", "frames": 1}, r"--frames 1: give at least 2"),
])
def test_bad_render_arguments_name_what_is_wrong(mujoco_run, kwargs, words):
    with pytest.raises(ConfigError, match=words):
        render_run(mujoco_run, **kwargs)
