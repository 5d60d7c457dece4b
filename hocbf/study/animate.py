"""`hocbf plot --animate`: a GIF per cell of one rollout per method (the first start unsafe under nominal),
with the obstacles drawn where they are at each frame (matplotlib `PillowWriter`)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

from . import style as st  # noqa: E402
from .config import Cell, StudyConfig  # noqa: E402
from .plots import (Arrays, _limits, _plane, cell_slugs, h_starts, load_run, obstacle_fields,  # noqa: E402
                    trajectories_of)
from .scene import build_system  # noqa: E402

#: at most this many frames per GIF (rollouts are subsampled), shown at FPS
FRAMES, FPS, DPI = 50, 10, 80


def animate_cell(config: StudyConfig, cell: Cell, arrays: Arrays, path: Path) -> Path:
    """``path`` (.gif): the start `h_starts` picks first, under every method, moving with the obstacles."""
    methods = [m for m in config.evaluation.methods if m in arrays]
    plane, system = _plane(config), build_system(config)
    xlim, ylim = _limits(config, arrays, plane)
    i = h_starts(config, arrays)[0]
    t = next(iter(arrays.values()))["t"]
    last = max(int(arrays[m]["steps"][i]) for m in methods)
    ks = np.unique(np.linspace(0, last, min(FRAMES, last + 1)).round().astype(int))
    gx, gy, fields, _ = obstacle_fields(config, cell, xlim, ylim, [float(t[k]) for k in ks], n=200)
    with st.figure_style():
        fig, ax = plt.subplots(figsize=(5.6, 5.6 * (ylim[1] - ylim[0]) / (xlim[1] - xlim[0]) + 0.6))
        ax.set_xlim(*xlim), ax.set_ylim(*ylim), ax.set_aspect("equal")
        ax.set_xlabel(st.state_label(system, plane[0])), ax.set_ylabel(st.state_label(system, plane[1]))
        if config.goal is not None:
            c, w = config.goal.center, config.goal.half_width
            ax.add_patch(plt.Rectangle((c[0] - w, c[1] - w), 2 * w, 2 * w, color=st.GOAL, alpha=0.35, lw=0))
        trails, robots = {}, {}
        for k, m in enumerate(methods):
            s = st.method_style(m, k)
            trails[m], = ax.plot([], [], color=s["color"], ls=s["ls"], lw=1.6, label=m)
            robots[m], = ax.plot([], [], marker=s["marker"], color=s["color"], mec="k", ms=7, ls="")
        ax.legend(loc="upper left", title="method (one start)")
        rgba = np.array(matplotlib.colors.to_rgba(st.OBSTACLE, 0.8))

        def mask(h: np.ndarray) -> np.ndarray:  # the obstacle (h < 0) as an RGBA image: one cheap artist
            return (h < 0)[..., None] * rgba

        obstacle = ax.imshow(mask(fields[0]), extent=(*xlim, *ylim), origin="lower", interpolation="bilinear",
                             zorder=0, aspect="equal")

        def draw(frame: int):
            k = ks[frame]
            obstacle.set_data(mask(fields[frame]))
            for m in methods:
                a = arrays[m]
                j = min(k, int(a["steps"][i]))
                xy = a["x"][i, : j + 1][:, plane]
                trails[m].set_data(xy[:, 0], xy[:, 1])
                robots[m].set_data([xy[-1, 0]], [xy[-1, 1]])
            ax.set_title(f"{config.name} — {cell.name}: start {i}, t = {float(t[k]):.1f}")
            return [obstacle, *trails.values(), *robots.values()]

        fig.tight_layout()  # once: a layout engine would re-run on every frame
        anim = FuncAnimation(fig, draw, frames=len(ks), blit=False)
        path.parent.mkdir(parents=True, exist_ok=True)
        anim.save(path, writer=PillowWriter(fps=FPS), dpi=DPI)
        plt.close(fig)
    return path


def animate_run(out: Path) -> list[Path]:
    """A GIF per cell of the run in ``out`` into ``out/figures/animation-<cell>.gif``; the written paths."""
    out = Path(out)
    config, _ = load_run(out)
    slugs, written = cell_slugs(config.cells), []
    for cell in config.cells:
        arrays = trajectories_of(out, cell)
        if arrays:
            written.append(animate_cell(config, cell, arrays, out / "figures" / f"animation-{slugs[cell.index]}.gif"))
    return written
