"""`hocbf plot --animate`: a GIF per cell of one rollout per method (the first start unsafe under nominal),
with the obstacles drawn where they are at each frame (matplotlib `PillowWriter`)."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402

from . import results  # noqa: E402
from . import style as st  # noqa: E402
from .config import Cell, StudyConfig  # noqa: E402
from .plots import (Arrays, _limits, _plane, cell_slugs, h_starts, label_plane_grid, load_run,  # noqa: E402
                    obstacle_fields, recorded, trajectories_of)
from .scene import build_system  # noqa: E402

#: at most this many frames per GIF (rollouts are subsampled), shown at FPS; inches of one method's panel
FRAMES, FPS, DPI, PANEL = 50, 10, 100, 3.6


def animate_cell(config: StudyConfig, cell: Cell, arrays: Arrays, path: Path) -> Path:
    """``path`` (.gif): the start `h_starts` picks first, one panel per method (at most 3 a row), moving with
    the obstacles; each panel's title says whether that rollout stayed safe."""
    methods = [m for m in config.evaluation.methods if m in arrays]
    plane, system = _plane(config), build_system(config)
    xlim, ylim = _limits(config, arrays, plane, cell)
    i = h_starts(config, arrays)[0]
    t = max((arrays[m]["t"] for m in methods), key=len)  # the longest recorded clock (a rollout stops at the goal)
    last = min(max(int(arrays[m]["steps"][i]) for m in methods), len(t) - 1)
    ks = np.unique(np.linspace(0, last, min(FRAMES, last + 1)).round().astype(int))
    gx, gy, fields, _ = obstacle_fields(config, cell, xlim, ylim, [float(t[k]) for k in ks], n=200)
    cols = min(3, len(methods))
    rows = -(-len(methods) // cols)
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    rgba = np.array(matplotlib.colors.to_rgba(st.OBSTACLE, 0.8))

    def mask(h: np.ndarray) -> np.ndarray:  # the obstacle (h < 0) as an RGBA image: one cheap artist
        return (h < 0)[..., None] * rgba

    with st.figure_style():
        fig, axes = plt.subplots(rows, cols, figsize=(PANEL * cols + 0.5, PANEL * aspect * rows + 1.0),
                                 squeeze=False, sharex=True, sharey=True)
        obstacles, trails, robots = [], {}, {}
        for k, (ax, m) in enumerate(zip(axes.flat, methods)):
            s = st.method_style(m, k)
            ax.set_xlim(*xlim), ax.set_ylim(*ylim), ax.set_aspect("equal")
            if config.goal is not None:
                c, w = config.goal.center, config.goal.half_width
                ax.add_patch(plt.Rectangle((c[0] - w, c[1] - w), 2 * w, 2 * w, color=st.GOAL, alpha=0.35, lw=0))
            obstacles.append(ax.imshow(mask(fields[0]), extent=(*xlim, *ylim), origin="lower",
                                       interpolation="bilinear", zorder=0, aspect="equal"))
            trails[m], = ax.plot([], [], color=s["color"], lw=2.0)
            robots[m], = ax.plot([], [], marker=s["marker"], color=s["color"], mec="k", ms=8, ls="")
            low = float(arrays[m]["min_h"][i])
            ax.set_title(f"{m}: {'collides' if low < 0 else 'safe'} (min h = {low:.2f})", color=s["color"])
        label_plane_grid(axes, system, plane, len(methods))
        head = fig.suptitle("")

        def draw(frame: int):
            k = ks[frame]
            for obstacle in obstacles:
                obstacle.set_data(mask(fields[frame]))
            for m in methods:
                a = arrays[m]
                j = min(k, int(a["steps"][i]))
                xy = a["x"][i, : j + 1][:, plane]
                trails[m].set_data(xy[:, 0], xy[:, 1])
                robots[m].set_data([xy[-1, 0]], [xy[-1, 1]])
            head.set_text(f"{config.name} — {cell.name}: start {i}, t = {float(t[k]):.1f}")
            return [*obstacles, *trails.values(), *robots.values(), head]

        draw(0)
        fig.tight_layout()  # once: a layout engine would re-run on every frame
        anim = FuncAnimation(fig, draw, frames=len(ks), blit=False)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            anim.save(path, writer=PillowWriter(fps=FPS), dpi=DPI)
        except OSError as exc:  # a full disk: no partial GIF left behind, and the file named
            path.unlink(missing_ok=True)
            raise results.disk_full(path, exc) or exc
        finally:
            plt.close(fig)
    return path


def animate_run(out: Path, imports: Sequence[str] = ()) -> list[Path]:
    """A GIF per cell of the run in ``out`` into ``out/figures/animation-<cell>.gif`` (none for a study without
    a plane: its figures plot against time); the written paths. ``imports``: `hocbf.study.plots.load_run`."""
    out = Path(out)
    config, _ = load_run(out, imports)
    if not _plane(config):
        return []
    slugs, written = cell_slugs(config.cells), []
    with recorded(out, written):  # the GIFs are the run's figures: a fresh run deletes them, none is foreign
        for cell in config.cells:
            arrays = trajectories_of(out, cell)
            if arrays:
                written.append(animate_cell(config, cell, arrays,
                                            out / "figures" / f"animation-{slugs[cell.index]}.gif"))
    return written
