"""`hocbf render`: frames of one recorded rollout of a finished run, a PNG strip or a GIF, one panel per method.

The frames replay the *stored* true states (``OUT/trajectories``), so the picture is exactly the recorded run: on a
MuJoCo plant each state is posed in the plant's model (chassis at ``(x, y, θ)``, the mocap obstacles where they
were at that time) and drawn by mujoco's offscreen `mujoco.Renderer` (a map of the plotted window with a close-up
of the robot inset); on any other plant the same frames are drawn by matplotlib.
"""
from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

from ..errors import ConfigError  # noqa: E402
from ..output_path import writable_file  # noqa: E402
from . import results  # noqa: E402
from . import style as st  # noqa: E402
from .config import Cell, StudyConfig  # noqa: E402
from .plants import build_plant, system_changes  # noqa: E402
from .plots import (Arrays, _limits, _plane, cell_slugs, h_starts, load_run, obstacle_fields,  # noqa: E402
                    position_entries, trajectories_of)
from .scene import build_system  # noqa: E402

#: what `render_run` writes
FORMATS = ("png", "gif")
#: frames of a PNG strip; at most this many frames of a GIF (shown at FPS)
STRIP_FRAMES, GIF_FRAMES, FPS = 6, 60, 8
#: pixels of one square panel
SIZE = 360
#: the methods drawn when none are named (those of them the run has), else every method of the run
DEFAULT_METHODS = ("nominal", "learned")

Image = np.ndarray  # (H, W, 3) uint8
Frame = Callable[[np.ndarray, float, str], Image]  # (states so far (k+1, n), time, method) -> image


@dataclass
class Recorded:
    """One method's stored rollout of one start: states ``x: (T+1, n)``, ``min_i h_i`` per step ``h: (T+1,)``
    (or ``None``), and its last step ``steps``."""

    method: str
    x: np.ndarray
    h: np.ndarray | None
    steps: int
    reached: bool = False
    lost: bool = False

    def upto(self, k: int) -> np.ndarray:
        """The states ``(j+1, n)`` until step ``k`` (held at the last one after the rollout ended)."""
        return self.x[: min(k, self.steps) + 1]

    def h_at(self, k: int) -> float:
        return float("nan") if self.h is None else float(self.h[min(k, self.steps)])

    def closest(self) -> int:
        """The step of the smallest ``h`` (the closest approach; 0 without ``h``)."""
        return 0 if self.h is None else int(np.argmin(self.h[: self.steps + 1]))

    def caption(self, k: int) -> tuple[str, str]:
        """The text of frame ``k`` (``h`` there; whether the rollout has ended) and its colour (vermillion
        inside an obstacle)."""
        h = self.h_at(k)
        text = "" if h != h else f"h = {h:.2f}"
        if k > self.steps:
            text += " (lost: NaN)" if self.lost else " (at the goal)" if self.reached else " (ended)"
        return text.strip(), (st.UNSAFE if h < 0 else "k")


def render_run(out: Path, cell: str | None = None, start: int | None = None, methods: Sequence[str] | None = None,
               fmt: str = "png", frames: int | None = None, path: str | os.PathLike | None = None, size: int = SIZE,
               imports: Sequence[str] = ()) -> Path:
    """Frames of rollout ``start`` of ``cell`` (default: the first cell, the first start unsafe under nominal)
    under ``methods`` into ``path`` (default ``OUT/figures/render-<cell>-start<i>.<fmt>``; a folder: that file
    name in it; no suffix: ``.<fmt>`` added, see `destination`); the written path.

    `hocbf.study.render_gl.NoGLError` where a MuJoCo plant's run cannot be drawn for want of OpenGL. The run's
    own imports are not run (``imports``: `hocbf.study.plots.load_run`)."""
    out = Path(out)
    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt!r}: hocbf render writes {' or '.join(FORMATS)}")
    if frames is not None and (frames < 1 or (fmt == "gif" and frames < 2)):
        raise ConfigError(f"--frames {frames}: give at least {2 if fmt == 'gif' else 1}")
    config, _ = load_run(out, imports)
    if not _plane(config):
        raise ConfigError(f"{out}: the study's position has one state entry ({position_entries(config)}), so there "
                          "is no plane to replay it in; its figures plot the states against time: hocbf plot "
                          f"{out}")
    the_cell = _pick_cell(config, cell, out)
    arrays = trajectories_of(out, the_cell)
    if not arrays:
        raise ConfigError(f"{out}: cell {the_cell.name!r} has no stored rollouts (it failed or has not run yet: "
                          f"see the error column of {out / results.CSV})")
    shown = _pick_methods(config, arrays, methods)
    i = _pick_start(config, arrays, start)
    rolls = [Recorded(m, arrays[m]["x"][i].astype(np.float64),
                      arrays[m]["h"][i].min(-1) if "h" in arrays[m] else None, int(arrays[m]["steps"][i]),
                      bool(arrays[m]["reached_goal"][i]), bool(arrays[m].get("nonfinite", [False] * (i + 1))[i]))
             for m in shown]
    t = max((arrays[m]["t"] for m in shown), key=len)  # the longest recorded clock
    last = min(max(r.steps for r in rolls), len(t) - 1)
    n = frames or (STRIP_FRAMES if fmt == "png" else GIF_FRAMES)
    ks = np.unique(np.linspace(0, last, min(n, last + 1)).round().astype(int))
    if fmt == "png":
        ks = _with_moments(ks, [min(r.closest(), last) for r in rolls if r.h is not None and r.h.min() < 0])
    default = f"render-{cell_slugs(config.cells)[the_cell.index]}-start{i}.{fmt}"
    target = out / "figures" / default if path is None else destination(path, default, fmt)
    xlim, ylim = _window(config, arrays, rolls)
    frame, engine = _frame_maker(config, the_cell, rolls, xlim, ylim, size)
    images = [[frame(r.upto(k), float(t[k]), r.method) for k in ks] for r in rolls]
    title = f"{config.name} — {the_cell.name}: start {i}, {engine}"
    times = [float(t[k]) for k in ks]
    (_strip if fmt == "png" else _gif)(images, rolls, list(ks), times, title, target)
    if target.resolve().is_relative_to(out.resolve()):
        results.record_figures(out, [target])  # a fresh run deletes it
    return target


def destination(path: str | os.PathLike, default: str, fmt: str) -> Path:
    """The file ``--to path`` writes, resolved before any drawing: a folder (existing, or a path ending in ``/``)
    gets ``default`` in it, a name without a suffix gets ``.<fmt>``; the other format's suffix is refused, and so
    is a path that cannot be written (`hocbf.output_path.writable_file`)."""
    text = os.fspath(path)
    if not text.strip():
        raise ConfigError("--to is empty: give the file to write, e.g. render.png, or a folder")
    name = Path(text)
    if not (text.endswith(("/", os.sep)) or name.is_dir()):
        suffix = name.suffix.lower()
        if suffix in {f".{f}" for f in FORMATS} - {f".{fmt}"}:
            raise ConfigError(f"--to {text}: a {suffix} file, but --format {fmt} writes a .{fmt}; name it "
                              f"{name.with_suffix('.' + fmt)} or pass --format {suffix[1:]}")
        if suffix != f".{fmt}":
            text = f"{text}.{fmt}"
    return writable_file(text, default, "--to")


def _with_moments(ks: np.ndarray, moments: list[int]) -> np.ndarray:
    """The frames ``ks`` with each of ``moments`` (a collision's deepest step) in place of the nearest frame that
    is neither the first, the last nor another moment."""
    ks, fixed = ks.copy(), {int(ks[0]), int(ks[-1])}
    for k in dict.fromkeys(moments):
        free = [j for j, kj in enumerate(ks) if int(kj) not in fixed]
        if k not in ks and free:
            ks[min(free, key=lambda j: abs(int(ks[j]) - k))] = k
        fixed.add(k)
    return np.unique(ks)


def _window(config: StudyConfig, arrays: Arrays, rolls: list[Recorded]) -> tuple[tuple, tuple]:
    """The drawn window: the figures' (``[plot]`` limits), widened to hold the drawn paths, square."""
    plane = _plane(config)
    (x0, x1), (y0, y1) = _limits(config, arrays, plane)  # the drawn paths widen it below
    pts = np.concatenate([r.x[: r.steps + 1][:, plane] for r in rolls])
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts):
        pad = 0.03 * max(x1 - x0, y1 - y0)
        x0, x1 = min(x0, pts[:, 0].min() - pad), max(x1, pts[:, 0].max() + pad)
        y0, y1 = min(y0, pts[:, 1].min() - pad), max(y1, pts[:, 1].max() + pad)
    half, cx, cy = 0.5 * max(x1 - x0, y1 - y0), 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return (cx - half, cx + half), (cy - half, cy + half)


def _pick_cell(config: StudyConfig, name: str | None, out: Path) -> Cell:
    if name is None:
        return config.cells[0]
    for c in config.cells:
        if c.name == name:
            return c
    raise ConfigError(f"{out}: no sweep cell {name!r}; the cells are {[c.name for c in config.cells]}")


def _pick_methods(config: StudyConfig, arrays: Arrays, methods: Sequence[str] | None) -> list[str]:
    have = [m for m in config.evaluation.methods if m in arrays]
    if not methods:
        return [m for m in DEFAULT_METHODS if m in arrays] or have
    missing = [m for m in methods if m not in arrays]
    if missing:
        raise ConfigError(f"--method {', '.join(missing)}: no stored rollouts in this run (a method without a "
                          f"model, like oracle on a physics plant, is not run); the run has {have}")
    return list(dict.fromkeys(methods))


def _pick_start(config: StudyConfig, arrays: Arrays, start: int | None) -> int:
    n = next(iter(arrays.values()))["x"].shape[0]
    if start is None:
        return h_starts(config, arrays)[0]
    if not 0 <= start < n:
        raise ConfigError(f"--start {start}: the run has starts 0 to {n - 1}")
    return start


def _frame_maker(config: StudyConfig, cell: Cell, rolls: list[Recorded], xlim: tuple, ylim: tuple,
                 size: int) -> tuple[Frame, str]:
    """How one frame is drawn: MuJoCo where the cell's plant can pose a recorded state, else matplotlib."""
    nominal = build_system(config)  # the plant alone: no controller (a policy file) is loaded to replay states
    plant = build_plant(config, cell, nominal, nominal.with_params(**system_changes(cell))) \
        if config.plant is not None else None
    while plant is not None and hasattr(plant, "inner"):  # wrappers change what is measured, not the body
        plant = plant.inner
    if plant is not None and hasattr(plant, "posed") and hasattr(plant, "mj_model"):
        from .render_mujoco import MujocoFrames

        return MujocoFrames(plant, config, rolls, xlim, ylim, size), "MuJoCo replay of the recorded states"
    return PlotFrames(config, cell, xlim, ylim, size), f"replay of the recorded states ({_plant_name(config)})"


def _plant_name(config: StudyConfig) -> str:
    return f"plant {config.plant.name!r}" if config.plant is not None else f"model {config.system.name!r}"


class PlotFrames:
    """matplotlib frames: the obstacles (``h < 0``) at the frame's time, the goal, the path so far, the state."""

    def __init__(self, config: StudyConfig, cell: Cell, xlim: tuple, ylim: tuple, size: int) -> None:
        self.config, self.cell, self.xlim, self.ylim, self.size = config, cell, xlim, ylim, size
        self.plane, self.system = _plane(config), build_system(config)

    def __call__(self, x: np.ndarray, t: float, method: str) -> Image:
        color = st.method_style(method)["color"]
        gx, gy, fields, _ = obstacle_fields(self.config, self.cell, self.xlim, self.ylim, [t], n=160)
        with st.figure_style():
            fig = plt.figure(figsize=(self.size / 100, self.size / 100), dpi=100)
            ax = fig.add_axes((0, 0, 1, 1))
            ax.contourf(gx, gy, fields[0], levels=[-np.inf, 0.0], colors=[st.OBSTACLE], alpha=0.8)
            ax.contour(gx, gy, fields[0], levels=[0.0], colors=[st.OBSTACLE_EDGE], linewidths=0.8)
            if self.config.goal is not None:
                c, w = self.config.goal.center, self.config.goal.half_width
                ax.add_patch(plt.Rectangle((c[0] - w, c[1] - w), 2 * w, 2 * w, color=st.GOAL, alpha=0.35, lw=0))
            xy = x[:, self.plane]
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.6)
            ax.plot(*xy[-1], marker="o", color=color, mec="k", ms=7)
            ax.set_xlim(*self.xlim), ax.set_ylim(*self.ylim), ax.set_aspect("equal"), ax.set_axis_off()
            fig.canvas.draw()
            image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
            plt.close(fig)
        return image


def _outcome(r: Recorded) -> str:
    if r.h is None:
        return r.method
    low = float(r.h[: r.steps + 1].min())
    return f"{r.method}\n{'collides' if low < 0 else 'safe'}, min h = {low:.2f}"


def _strip(images: list[list[Image]], rolls: list[Recorded], ks: list[int], times: list[float], title: str,
           path: Path) -> None:
    """A PNG: a row per method, a column per frame, time above each column, ``h`` in each panel."""
    rows, cols = len(images), len(images[0])
    with st.figure_style():
        fig, axes = plt.subplots(rows, cols, figsize=(2.3 * cols + 0.8, 2.3 * rows + 0.7), squeeze=False,
                                 layout="constrained")
        for r, (row, roll) in enumerate(zip(images, rolls)):
            for c, image in enumerate(row):
                ax = axes[r, c]
                ax.imshow(image), ax.set_xticks([]), ax.set_yticks([])
                text, color = roll.caption(ks[c])
                ax.text(0.03, 0.04, text, transform=ax.transAxes, color=color, fontsize=9,
                        bbox={"facecolor": "white", "alpha": 0.8, "lw": 0, "pad": 1.5})
                if r == 0:
                    ax.set_title(f"t = {times[c]:.1f}")
            axes[r, 0].set_ylabel(_outcome(roll), color=st.method_style(roll.method)["color"], fontsize=10)
        fig.suptitle(title)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path)
        plt.close(fig)


def _gif(images: list[list[Image]], rolls: list[Recorded], ks: list[int], times: list[float], title: str,
         path: Path) -> None:
    """A GIF: the methods side by side, one frame per stored time, ``t`` and each method's ``h`` captioned."""
    cols = len(images)
    with st.figure_style():
        fig, axes = plt.subplots(1, cols, figsize=(3.9 * cols, 4.4), squeeze=False)
        shown, labels = [], []
        for ax, row, roll in zip(axes[0], images, rolls):
            shown.append(ax.imshow(row[0]))
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title(roll.method, color=st.method_style(roll.method)["color"])
            labels.append(ax.text(0.03, 0.04, "", transform=ax.transAxes, fontsize=9,
                                  bbox={"facecolor": "white", "alpha": 0.8, "lw": 0, "pad": 1.5}))
        head = fig.suptitle(f"{title}\nt = {times[0]:.1f}")
        fig.tight_layout()

        def draw(j: int) -> list:
            for image, label, row, roll in zip(shown, labels, images, rolls):
                image.set_data(row[j])
                text, color = roll.caption(ks[j])
                label.set_text(text), label.set_color(color)
            head.set_text(f"{title}\nt = {times[j]:.1f}")
            return [*shown, *labels, head]

        path.parent.mkdir(parents=True, exist_ok=True)
        FuncAnimation(fig, draw, frames=len(ks), blit=False).save(path, writer=PillowWriter(fps=FPS), dpi=100)
        plt.close(fig)
