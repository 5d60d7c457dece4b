"""Figures of a finished run (matplotlib, Agg; PNG + PDF): trajectories per cell and method over the
obstacles (the paper's Figs. 2-6), ``h(t)`` per method (Fig. 7b), safe rate vs uncertainty level; the
style (palette, labels, fonts) is `hocbf.study.style`."""
from __future__ import annotations

import contextlib
import copy
import re
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator  # noqa: E402

from ..errors import ConfigError, HocbfError  # noqa: E402
from ..simulate import barrier_values  # noqa: E402
from . import results  # noqa: E402
from . import style as st  # noqa: E402
from .config import Cell, StudyConfig, parse_study  # noqa: E402
from .imports import resolve_imports  # noqa: E402
from .scene import build_barriers, build_system  # noqa: E402

#: file formats matplotlib writes here
FORMATS = ("png", "pdf", "svg", "jpg", "jpeg", "eps", "ps", "tif", "tiff", "webp")
#: the methods' colours (kept for callers; the full style is `style.METHOD_STYLE`)
COLORS = {m: s["color"] for m, s in st.METHOD_STYLE.items()}
Arrays = dict[str, dict[str, np.ndarray]]


def slug(name: str) -> str:
    """A file-name-safe form of a cell name (letters of any script kept: "α" and "β" differ)."""
    return re.sub(r"[^\w.=-]+", "_", name).strip("_") or "cell"


def cell_slugs(cells: Sequence[Cell]) -> dict[int, str]:
    """One distinct file-name part per cell (``-NNN`` appended where two cells' slugs collide)."""
    names = [slug(c.name) for c in cells]
    return {c.index: n if names.count(n) == 1 else f"{n}-{c.index:03d}" for c, n in zip(cells, names)}


def check_formats(formats: Sequence[str]) -> tuple[str, ...]:
    """``formats`` if matplotlib writes each of them, else a `ConfigError` naming the bad one."""
    for fmt in formats:
        if fmt.lower() not in FORMATS:
            raise ConfigError(f"--format {fmt!r}: not an image format; choose from {', '.join(FORMATS)}")
    return tuple(f.lower() for f in formats)


def _save(fig: plt.Figure, path: Path, formats: Sequence[str]) -> list[Path]:
    """``path.FMT`` for each format, each written atomically (a failed write leaves no partial figure)."""
    written = []
    try:
        for fmt in formats:
            target = path.parent / f"{path.name}.{fmt}"
            results.atomic_write(target, lambda fh, fmt=fmt: fig.savefig(fh, format=fmt, bbox_inches="tight"))
            written.append(target)
            for journal in _JOURNALS:  # recorded even if the next format fails
                journal.append(target)
    finally:
        plt.close(fig)
    return written


def position_entries(config: StudyConfig) -> list[int]:
    """The state entries that are the position: the goal's, else the box sampler's, else the first two (one
    where the starts have a single entry)."""
    if config.goal is not None:
        return list(config.goal.position)
    s = config.sampler
    if s.kind == "box" and s.position:
        return list(s.position)
    given = s.state if s.kind == "fixed" else s.states[0] if s.kind == "list" and s.states else s.fill
    return [0] if given is not None and len(given) == 1 else [0, 1]


def _plane(config: StudyConfig) -> list[int]:
    """The two state entries drawn as the plane: the first two position entries (a 3-entry position is drawn
    projected on them); ``[]`` where the position has one entry (the figures then plot against time)."""
    entries = position_entries(config)
    return entries[:2] if len(entries) >= 2 else []


#: the plotted window reaches at most this share of the scene's size beyond it (diverging rollouts leave it)
BEYOND_SCENE = 0.25


def _box(points: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
    """The bounding box ``(lo, hi)`` of the finite rows of ``points`` (each ``(k, 2)``), or ``None``."""
    allp = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in points]) if points else \
        np.zeros((0, 2))
    allp = allp[np.isfinite(allp).all(1)]
    return (allp.min(0), allp.max(0)) if len(allp) else None


def scene_box(config: StudyConfig, cell: Cell, arrays: Arrays, plane: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The box of the starts, the start region, the goal and the barriers' boundary (``h = 0``) near them."""
    core = [a["x"][:, 0][:, plane] for a in arrays.values()]
    if config.goal is not None:
        c, w = np.asarray(config.goal.center, dtype=np.float64)[:2], config.goal.half_width
        core.append(np.stack([c - w, c + w]))
    s = config.sampler
    if _start_box(config, plane):
        core.append(np.stack([np.asarray(s.low[:2]), np.asarray(s.high[:2])]))
    lo, hi = _box(core) or (np.zeros(2), np.ones(2))
    reach = max(float((hi - lo).max()), 1.0)
    xlim, ylim = (lo[0] - reach, hi[0] + reach), (lo[1] - reach, hi[1] + reach)
    gx, gy, fields, _ = obstacle_fields(config, cell, xlim, ylim, snapshot_times(config, arrays), n=120)
    edges = []
    for h in fields:
        neg = h < 0
        edge = np.zeros_like(neg)
        edge[1:] |= neg[1:] != neg[:-1]
        edge[:, 1:] |= neg[:, 1:] != neg[:, :-1]
        edges.append(np.stack([gx[edge], gy[edge]], 1))
    return _box([np.stack([lo, hi]), *edges])


def _start_box(config: StudyConfig, plane: list[int]) -> bool:
    """Whether the starts are drawn from a box over the plane's two entries (first two of its position)."""
    s = config.sampler
    return s.kind == "box" and len(s.position) >= 2 and list(s.position[:2]) == plane


def _limits(config: StudyConfig, arrays: Arrays, plane: list[int], cell: Cell | None = None) -> tuple[tuple, tuple]:
    """The plotted window: ``[plot] xlim/ylim`` exactly where set, else the rollouts, clipped to the scene
    (`scene_box`: starts, goal, barriers) and `BEYOND_SCENE` of its size around it, padded."""
    if config.plot.xlim and config.plot.ylim:
        return tuple(map(float, config.plot.xlim)), tuple(map(float, config.plot.ylim))
    lo, hi = scene_box(config, cell or config.cells[0], arrays, plane)
    grow = BEYOND_SCENE * (hi - lo).max()
    data = _box([a["x"][..., plane] for a in arrays.values()])
    if data is not None:
        lo, hi = np.maximum(np.minimum(lo, data[0]), lo - grow), np.minimum(np.maximum(hi, data[1]), hi + grow)
    pad = 0.05 * (hi - lo).max() + 0.1
    lo, hi = lo - pad, hi + pad
    xlim = config.plot.xlim or (lo[0], hi[0])
    ylim = config.plot.ylim or (lo[1], hi[1])
    return (float(xlim[0]), float(xlim[1])), (float(ylim[0]), float(ylim[1]))


def leaves(xy: np.ndarray, xlim: tuple, ylim: tuple) -> bool:
    """Whether the path ``xy: (T, 2)`` leaves the window (a lost, non-finite point counts as leaving)."""
    return bool(np.any(~np.isfinite(xy).all(1) | (xy[:, 0] < xlim[0]) | (xy[:, 0] > xlim[1]) |
                       (xy[:, 1] < ylim[0]) | (xy[:, 1] > ylim[1])))


def obstacle_fields(config: StudyConfig, cell: Cell, xlim: tuple, ylim: tuple, times: Sequence[float],
                    n: int = 240) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], bool]:
    """``min_i h_i`` on an ``n × n`` grid of the plane at each of ``times`` (other state entries 0 or the
    sampler's ``fill``); also whether any barrier varies in time."""
    system = build_system(config)
    barriers = build_barriers(config, cell)
    plane = _plane(config)
    gx, gy = np.meshgrid(np.linspace(*xlim, n), np.linspace(*ylim, n))
    base = torch.zeros(system.state_dim, dtype=torch.float64)
    if config.sampler.fill is not None:
        base = torch.as_tensor(config.sampler.fill, dtype=torch.float64)
    x = base.expand(n * n, system.state_dim).clone()
    x[:, plane[0]] = torch.as_tensor(gx.reshape(-1))
    x[:, plane[1]] = torch.as_tensor(gy.reshape(-1))

    def field(t: float) -> np.ndarray:
        tt = torch.full((n * n,), float(t), dtype=torch.float64)
        with torch.no_grad():
            h = barrier_values(barriers, x, tt).min(1).values
        return h.numpy().reshape(n, n)

    t0 = times[0] if len(times) else 0.0
    fields = [field(t) for t in times] if len(times) else [field(t0)]
    moving = not np.allclose(field(t0), field(t0 + 10.0))
    return gx, gy, fields, moving


def snapshot_times(config: StudyConfig, arrays: Arrays) -> list[float]:
    """The times the obstacles are drawn at: ``[plot] times`` inside the rollouts (else 4 spread over them)."""
    t = next(iter(arrays.values()))["t"]
    last = max(int(a["steps"].max()) for a in arrays.values()) if arrays else len(t) - 1
    t_end = float(t[min(last, len(t) - 1)])
    if config.plot.times is not None:
        inside = [float(s) for s in config.plot.times if float(t[0]) <= s <= t_end + 1e-9]
        if not inside or t_end - inside[-1] > 0.25 * (t_end - float(t[0])):
            inside.append(t_end)  # the rollouts run on well past the last configured time: show the end too
        return inside
    return list(np.linspace(float(t[0]), t_end, 4))


def first_violation(a: dict[str, np.ndarray], i: int) -> int | None:
    """The first step where rollout ``i`` has ``min_j h_j < 0`` (``None`` if it stays safe or h was not kept)."""
    if "h" not in a:
        return None
    last = int(a["steps"][i]) + 1
    bad = np.flatnonzero(a["h"][i, :last].min(-1) < 0)
    return int(bad[0]) if len(bad) else None


def _draw_scene(ax: plt.Axes, config: StudyConfig, scene: tuple, xlim: tuple, ylim: tuple) -> bool:
    """Obstacles (at each snapshot time if moving, light to dark), goal and start region; whether they move."""
    gx, gy, fields, moving = scene
    shown = fields if moving else fields[:1]
    for k, h in enumerate(shown):
        alpha = 0.25 + 0.55 * (k + 1) / len(shown) if moving else 0.7
        ax.contourf(gx, gy, h, levels=[-np.inf, 0.0], colors=[st.OBSTACLE], alpha=alpha, zorder=1)
        ax.contour(gx, gy, h, levels=[0.0], colors=[st.OBSTACLE_EDGE], linewidths=0.8, zorder=1)
    if config.goal is not None:
        c, w = config.goal.center, config.goal.half_width
        ax.add_patch(plt.Rectangle((c[0] - w, c[1] - w), 2 * w, 2 * w, color=st.GOAL, alpha=0.35, lw=0, zorder=1))
    s = config.sampler
    if _start_box(config, _plane(config)):
        ax.add_patch(plt.Rectangle((s.low[0], s.low[1]), s.high[0] - s.low[0], s.high[1] - s.low[1],
                                   color=st.START, alpha=0.25, lw=0, zorder=1))
    ax.set_xlim(*xlim), ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    return moving


def _scene_legend(config: StudyConfig, times: list[float], moving: bool, any_violation: bool) -> list:
    """Legend handles for the colours and markers of the trajectory panels."""
    handles = [Line2D([], [], color=st.SAFE, lw=1.2, label="safe rollout (h ≥ 0 throughout)"),
               Line2D([], [], color=st.UNSAFE, lw=1.2, label="unsafe rollout (h < 0 somewhere)"),
               Line2D([], [], ls="", marker="o", color="k", ms=3, label="start")]
    if any_violation:
        handles.append(Line2D([], [], ls="", marker="X", color=st.UNSAFE, mec="k", mew=0.6, ms=7,
                              label="first violation (h < 0)"))
    label = "obstacle (h < 0)"
    if moving:
        label = f"obstacle at t = {', '.join(f'{t:g}' for t in times)} (light → dark)"
        handles.append(Line2D([], [], ls="", marker="*", color="k", ms=8, label="first robot at those times"))
    handles.append(Patch(color=st.OBSTACLE, alpha=0.8, label=label))
    if config.goal is not None:
        handles.append(Patch(color=st.GOAL, alpha=0.35, label="goal region"))
    if _start_box(config, _plane(config)):
        handles.append(Patch(color=st.START, alpha=0.25, label="start region"))
    return handles


def _rate_title(method: str, table: pd.DataFrame | None, cell: Cell, a: dict[str, np.ndarray]) -> str:
    """``method: k/N safe (p%)``, with the same percentage as the results table."""
    safe = a["min_h"] >= 0
    rate = float(safe.mean()) if len(safe) else float("nan")
    if table is not None and {"cell", "method", "safe_rate"} <= set(table.columns):
        row = table[(table["cell"] == cell.name) & (table["method"] == method)]
        if len(row):
            rate = float(row["safe_rate"].iloc[0])
    return f"{method}: {int(safe.sum())}/{len(safe)} safe ({st.percent(rate)})"


def label_plane_grid(axes: np.ndarray, system, plane: list[int], used: int) -> None:
    """Label a grid of plane panels ``axes`` ``(rows, cols)``: the plane's entries on the outer axes; the panels
    after the first ``used`` are blank."""
    for ax in axes[-1, :]:
        ax.set_xlabel(st.state_label(system, plane[0]))
    for ax in axes[:, 0]:
        ax.set_ylabel(st.state_label(system, plane[1]))
    for ax in list(axes.flat)[used:]:
        ax.axis("off")


def plot_trajectories(config: StudyConfig, cell: Cell, arrays: Arrays, path: Path,
                      formats: Sequence[str] = ("png", "pdf"), table: pd.DataFrame | None = None) -> list[Path]:
    """One panel per method: the rollouts of ``cell`` over its obstacles (unsafe ones in vermillion, their
    first violation marked), equal aspect within the study's ``[plot]`` limits."""
    methods = [m for m in config.evaluation.methods if m in arrays]
    plane = _plane(config)
    system = build_system(config)
    xlim, ylim = _limits(config, arrays, plane, cell)
    times = snapshot_times(config, arrays)
    cols = min(3, len(methods))
    rows = -(-len(methods) // cols)
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    panel = 3.3
    with st.figure_style():
        fig, axes = plt.subplots(rows, cols, figsize=(panel * cols + 0.4, panel * aspect * rows + 1.9),
                                 squeeze=False, sharex=True, sharey=True, layout="constrained")
        scene = obstacle_fields(config, cell, xlim, ylim, times)
        dt, moving, any_violation, outside = config.integration.dt, False, False, 0
        for ax, method in zip(axes.flat, methods):
            a = arrays[method]
            moving = _draw_scene(ax, config, scene, xlim, ylim)
            safe = a["min_h"] >= 0
            for i in range(a["x"].shape[0]):
                last = int(a["steps"][i]) + 1
                xy = a["x"][i, :last][:, plane]
                outside += leaves(xy, xlim, ylim)
                ax.plot(xy[:, 0], xy[:, 1], color=st.SAFE if safe[i] else st.UNSAFE, lw=0.8, alpha=0.85, zorder=2)
                ax.plot(xy[0, 0], xy[0, 1], "o", color="k", ms=2, zorder=3)
                k = first_violation(a, i)
                if k is not None:
                    any_violation = True
                    ax.plot(*xy[k], "X", color=st.UNSAFE, mec="k", mew=0.6, ms=7, zorder=4)
                if moving and i == 0:  # the first robot at the snapshot times, as in the paper's Fig. 7a
                    for t in times:
                        k = int(round((t - float(a["t"][0])) / dt))
                        if 0 <= k < last:
                            ax.plot(*a["x"][i, k][plane], "*", color="k", ms=7, zorder=4)
            ax.set_title(_rate_title(method, table, cell, a))
        label_plane_grid(axes, system, plane, len(methods))
        n = arrays[methods[0]]["x"].shape[0]
        window = ("[plot] xlim, ylim" if config.plot.xlim and config.plot.ylim else
                  "fitted to the starts, goal and barriers; set [plot] xlim, ylim to widen it")
        note = f"\n{outside} of the {n * len(methods)} rollouts leave the plotted window ({window})" if outside else ""
        entries = position_entries(config)
        if len(entries) > 2:
            rest = ", ".join(st.state_label(system, i).split(" (")[0] for i in entries[2:])
            note += f"\nprojected on the first two position entries (obstacles: the slice at {rest} = [sampler] fill, else 0)"
        fig.suptitle(f"{config.name} — {cell.name}: {n} starts per method{note}")
        fig.legend(handles=_scene_legend(config, times, moving, any_violation), loc="outside lower center",
                   ncol=min(3, 8), frameon=False)
        return _save(fig, path, formats)


#: at most this many state entries are drawn against time (the position entries first)
STATE_ROWS = 4


def _time_range(values: list[np.ndarray], keep: list[np.ndarray]) -> tuple[float, float]:
    """A y range of ``values`` (paths) between their 2nd and 98th percentiles, always holding ``keep``."""
    finite = np.concatenate([v[np.isfinite(v)] for v in values]) if values else np.zeros(0)
    must = np.concatenate([np.asarray(k, dtype=np.float64).ravel() for k in keep]) if keep else np.zeros(0)
    must = must[np.isfinite(must)]
    span = np.percentile(finite, [0, 2, 98, 100]) if len(finite) else np.zeros(4)
    # a few diverging paths would squash the rest: then the 2nd-98th percentiles, else every value
    core = span[1:3] if span[3] - span[0] > 3 * (span[2] - span[1]) + 1e-12 else span[[0, 3]]
    both = np.concatenate([core if len(finite) else np.zeros(0), must])
    lo, hi = (float(both.min()), float(both.max())) if len(both) else (0.0, 1.0)
    pad = 0.08 * (hi - lo) + (0.1 if hi - lo < 1e-9 else 0.0)
    return lo - pad, hi + pad


def time_field(config: StudyConfig, cell: Cell, entry: int, t: np.ndarray, ylim: tuple, state_dim: int,
               n: int = 160) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``min_i h_i`` on a grid of (time, state entry ``entry``), the other entries 0 or the sampler's ``fill``."""
    barriers = build_barriers(config, cell)
    gt, gy = np.meshgrid(np.linspace(float(t[0]), float(t[-1]), n), np.linspace(*ylim, n))
    base = torch.zeros(state_dim, dtype=torch.float64)
    if config.sampler.fill is not None and len(config.sampler.fill) == state_dim:
        base = torch.as_tensor(config.sampler.fill, dtype=torch.float64)
    x = base.expand(n * n, state_dim).clone()
    x[:, entry] = torch.as_tensor(gy.reshape(-1))
    with torch.no_grad():
        h = barrier_values(barriers, x, torch.as_tensor(gt.reshape(-1))).min(1).values
    return gt, gy, h.numpy().reshape(n, n)


def plot_states(config: StudyConfig, cell: Cell, arrays: Arrays, path: Path,
                formats: Sequence[str] = ("png", "pdf"), table: pd.DataFrame | None = None) -> list[Path]:
    """The states against time, a column per method and a row per state entry (the position first, at most
    `STATE_ROWS`): the figure of a system without a plane (one position entry). Unsafe rollouts in vermillion,
    their first violation marked; the goal's band on its entries."""
    methods = [m for m in config.evaluation.methods if m in arrays]
    system = build_system(config)
    n_state = next(iter(arrays.values()))["x"].shape[-1]
    entries = list(dict.fromkeys([*(i for i in position_entries(config) if i < n_state), *range(n_state)]))
    entries = entries[:STATE_ROWS]
    goal = {} if config.goal is None else {i: (c - config.goal.half_width, c + config.goal.half_width)
                                           for i, c in zip(config.goal.position, config.goal.center)}
    with st.figure_style():
        fig, axes = plt.subplots(len(entries), len(methods), figsize=(3.4 * len(methods) + 0.4,
                                                                      1.9 * len(entries) + 1.6),
                                 squeeze=False, sharex=True, sharey="row", layout="constrained")
        outside, any_violation = 0, False
        for r, i in enumerate(entries):
            paths = [arrays[m]["x"][j, : int(arrays[m]["steps"][j]) + 1, i] for m in methods
                     for j in range(arrays[m]["x"].shape[0])]
            lo, hi = _time_range(paths, [arrays[m]["x"][:, 0, i] for m in methods] + [np.asarray(goal.get(i, ()))])
            clock = max((a["t"] for a in arrays.values()), key=len)  # the longest recorded clock
            field = time_field(config, cell, i, clock, (lo, hi), n_state) if r == 0 and \
                i in position_entries(config) else None
            for c, method in enumerate(methods):
                a, ax = arrays[method], axes[r, c]
                safe = a["min_h"] >= 0
                if field is not None and (field[2] < 0).any():
                    ax.contourf(*field, levels=[-np.inf, 0.0], colors=[st.OBSTACLE], alpha=0.7, zorder=1)
                    ax.contour(*field, levels=[0.0], colors=[st.OBSTACLE_EDGE], linewidths=0.8, zorder=1)
                if i in goal:
                    ax.axhspan(*goal[i], color=st.GOAL, alpha=0.35, lw=0, zorder=1)
                for j in range(a["x"].shape[0]):
                    last = int(a["steps"][j]) + 1
                    t, v = a["t"][:last], a["x"][j, :last, i]
                    outside += r == 0 and bool(np.any(~np.isfinite(v) | (v < lo) | (v > hi)))
                    ax.plot(t, v, color=st.SAFE if safe[j] else st.UNSAFE, lw=0.9, alpha=0.85, zorder=2)
                    ax.plot(t[0], v[0], "o", color="k", ms=2.5, zorder=3)
                    k = first_violation(a, j)
                    if k is not None:
                        any_violation = True
                        ax.plot(t[k], v[k], "X", color=st.UNSAFE, mec="k", mew=0.6, ms=7, zorder=4)
                ax.set_ylim(lo, hi)
                if r == 0:
                    ax.set_title(_rate_title(method, table, cell, a))
                if c == 0:
                    ax.set_ylabel(st.state_label(system, i))
        for ax in axes[-1, :]:
            ax.set_xlabel(st.time_label(system))
        n = arrays[methods[0]]["x"].shape[0]
        note = (f"\n{outside} of the {n * len(methods)} rollouts leave the drawn range of "
                f"{st.state_label(system, entries[0])} (2nd-98th percentile, starts and goal)" if outside else "")
        fig.suptitle(f"{config.name} — {cell.name}: {n} starts per method, states against time{note}")
        handles = _scene_legend(config, [], False, any_violation)
        handles = [h for h in handles if h.get_label() not in ("obstacle (h < 0)", "start region")]
        handles.append(Patch(color=st.OBSTACLE, alpha=0.7, label=f"obstacle (h < 0) in {st.state_label(system, entries[0])}"
                             f", the other entries at the start fill"))
        if config.goal is not None:
            handles = [h if h.get_label() != "goal region" else Patch(color=st.GOAL, alpha=0.35, label="goal band")
                       for h in handles]
        fig.legend(handles=handles, loc="outside lower center", ncol=min(3, len(handles)), frameon=False)
        return _save(fig, path, formats)


def h_starts(config: StudyConfig, arrays: Arrays) -> list[int]:
    """The starts of the h(t) figure: the first ``plot.h_starts`` that are unsafe under ``nominal``
    (the informative ones), else the first ones."""
    n, first = config.plot.h_starts, next(iter(arrays.values()))
    if "nominal" in arrays:
        unsafe = np.flatnonzero(arrays["nominal"]["min_h"] < 0)
        if len(unsafe):
            return unsafe[:n].tolist()
    return list(range(min(n, first["x"].shape[0])))


#: below this |h| the h(t) axis is linear (symmetric-log above)
LINTHRESH = 0.1


def _symlog_ticks(lo: float, hi: float) -> list[float]:
    """Major ticks of a symlog axis: 0, ±LINTHRESH and the decades beyond (never two at one place)."""
    ticks = [0.0]
    for sign, bound in ((1, hi), (-1, lo)):
        v = LINTHRESH
        while v <= abs(bound) * 1.0001 or v == LINTHRESH:
            ticks.append(sign * v)
            v *= 10
    return sorted(ticks)


def plot_h(config: StudyConfig, cell: Cell, arrays: Arrays, path: Path,
           formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """``min_i h_i(t)`` of every method along a few starts (`h_starts`), one panel per start, until the goal;
    symmetric-log axis so that the dip below zero stays visible."""
    methods = [m for m in config.evaluation.methods if m in arrays and "h" in arrays[m]]
    missing = [m for m in config.evaluation.methods if m in arrays and "h" not in arrays[m]]
    starts = h_starts(config, arrays)
    system = build_system(config)
    with st.figure_style():
        fig, axes = plt.subplots(1, len(starts), figsize=(max(4.2 * len(starts), 5.6), 4.2), squeeze=False,
                                 sharey=True, layout="constrained")
        lo, hi = 0.0, LINTHRESH
        for ax, i in zip(axes.flat, starts):
            for k, method in enumerate(methods):
                a, s = arrays[method], st.method_style(method, k)
                last = int(a["steps"][i]) + 1
                h = a["h"][i, :last].min(-1)
                lo, hi = min(lo, float(h.min())), max(hi, float(h.max()))
                # the wide curves underneath: a method that coincides with another stays visible; a dotted
                # line is never thinner than 2 points
                lw = max(2.8 - 0.3 * k, 2.0 if s["ls"] not in ("-", "solid") else 1.3)
                ax.plot(a["t"][:last], h, color=s["color"], ls=s["ls"], lw=lw, alpha=0.9, label=method,
                        zorder=2 + k)
                j = first_violation(a, i)
                if j is not None:  # each later method's marker smaller, on top: coinciding ones show as rings
                    ax.plot(a["t"][j], h[j], "X", color=s["color"], mec="k", mew=0.6,
                            ms=5.0 + 1.4 * (len(methods) - 1 - k), zorder=10 + k)
            ax.axhline(0.0, color="k", lw=0.8, zorder=1)
            ax.set_title(f"start {i}")
            ax.set_xlabel(st.time_label(system))
        for ax in axes.flat:
            ax.set_yscale("symlog", linthresh=LINTHRESH, linscale=0.6)
            ax.yaxis.set_major_locator(FixedLocator(_symlog_ticks(lo, hi)))
            ax.yaxis.set_minor_locator(NullLocator())
            ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            ax.set_ylim(1.4 * lo if lo < -LINTHRESH else -1.4 * LINTHRESH, 1.6 * hi)
        axes[0, 0].set_ylabel(f"min over barriers of h(x(t), t)\n(symlog: linear for |h| < {LINTHRESH:g})")
        note = f"; {', '.join(missing)}: h not recorded" if missing else ""
        fig.suptitle(f"{config.name} — {cell.name}\nh along starts unsafe under nominal (X: first h < 0){note}")
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 6), frameon=False,
                   title="method")
        return _save(fig, path, formats)


def plot_safe_rate(config: StudyConfig, table: pd.DataFrame, path: Path,
                   formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """Safe rate, strict (``h ≥ 0``, left) and within the tolerance (``h ≥ −tol``, right), per method against
    the swept parameter (a row per scenario), or grouped bars per cell when the cells change several."""
    methods = [m for m in config.evaluation.methods if m in set(table["method"])]
    scenarios = list(dict.fromkeys(table["scenario"])) if "scenario" in table else [None]
    axis = config.axes[0] if len(config.axes) == 1 else None
    line = axis is not None and axis in table and table[axis].nunique() > 1
    tol = config.evaluation.tolerance
    kinds = [("safe_rate", "strict: h ≥ 0 throughout")]
    if "safe_rate_tol" in table and tol > 0:  # with no tolerance the second panel would repeat the first
        kinds.append(("safe_rate_tol", f"tolerant: h ≥ −{tol:g} throughout"))
    with st.figure_style():
        fig, axes = plt.subplots(len(scenarios), len(kinds), figsize=(4.6 * len(kinds), 3.4 * len(scenarios)),
                                 squeeze=False, sharey=True, layout="constrained")
        for r, scenario in enumerate(scenarios):
            part = table if scenario is None else table[table["scenario"] == scenario]
            for c, (col, what) in enumerate(kinds):
                ax = axes[r, c]
                if line:
                    span = float(part[axis].max() - part[axis].min()) or 1.0
                    for k, method in enumerate(methods):
                        s = st.method_style(method, k)
                        rows = part[part["method"] == method].sort_values(axis)
                        # a small sideways offset per method: coinciding curves stay apart
                        dx = (k - (len(methods) - 1) / 2) * 0.006 * span
                        # each later marker smaller, on top: coinciding points show as rings, none hidden
                        ms = 4.0 + 1.2 * (len(methods) - 1 - k)
                        lw = 1.5 if s["ls"] in ("-", "solid") else 1.9
                        ax.plot(rows[axis] + dx, rows[col], color=s["color"], ls=s["ls"], marker=s["marker"],
                                ms=ms, lw=lw, mfc="white" if k % 2 else s["color"], mew=1.2, label=method,
                                zorder=2 + k)
                    nominal = build_system(config).params.get(axis)  # a plant.* or train.* axis has none
                    ax.set_xlabel(axis if nominal is None else f"real {axis} (nominal {nominal:g})")
                else:
                    cells = list(dict.fromkeys(part["cell"]))
                    width = 0.8 / max(1, len(methods))
                    for k, method in enumerate(methods):
                        s = st.method_style(method, k)
                        rows = part[part["method"] == method].set_index("cell").reindex(cells)
                        bars = ax.bar(np.arange(len(cells)) + k * width, rows[col], width, color=s["color"],
                                      label=method, edgecolor="k", lw=0.4)
                        if len(cells) * len(methods) <= 24:  # a 0% bar is otherwise invisible
                            ax.bar_label(bars, labels=[st.percent(v) for v in rows[col]], fontsize=7, padding=1.5)
                    turn = len(cells) > 1 and max(len(c) for c in cells) * len(cells) > 40
                    ax.set_xticks(np.arange(len(cells)) + 0.4 - width / 2, cells, rotation=20 if turn else 0,
                                  ha="right" if turn else "center")
                    ax.set_xlabel("sweep cell")
                ax.set_ylim(-0.04, 1.04 if line else 1.12)
                ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: st.percent(v)))
                ax.set_title(f"{scenario + ': ' if scenario else ''}{what}")
                if c == 0:
                    ax.set_ylabel("safe rate (share of starts)")
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside right center", frameon=False, title="method",
                   borderaxespad=1.0)
        fig.suptitle(f"{config.name}: safe rate per method")
        return _save(fig, path, formats)


def load_run(out: Path, imports: Sequence[str] = ()) -> tuple[StudyConfig, pd.DataFrame]:
    """The study and the results table of the run in ``out``; a `ConfigError` that names the broken file.

    The run's own ``[study] imports`` (``study.json``) are *not* imported: a run folder from elsewhere runs no
    code when drawn. ``imports`` (``--import``: a file in the run folder, beside it, then here) are, where the figures
    need a plugin the run used; a missing one is a `ConfigError` that names it."""
    out = Path(out)
    try:
        manifest = results.read_manifest(out)
        table = results.read_results(out)
    except HocbfError:
        raise
    except Exception as exc:  # a damaged file from outside: name it
        raise ConfigError(f"{out}: the run's files cannot be read ({type(exc).__name__}: {exc})") from None
    if manifest is None or table is None or table.empty:
        raise ConfigError(f"{out} holds no finished run (no study.json or results.parquet): run `hocbf run` first")
    if not isinstance(manifest, dict) or not isinstance(manifest.get("config"), dict):
        raise ConfigError(f"{out / results.MANIFEST} has no 'config' table; it is written by `hocbf run`: "
                          "run the study again")
    missing = [c for c in ("cell", "method", "safe_rate") if c not in table.columns]
    if missing:
        raise ConfigError(f"{out / results.PARQUET} lacks the column(s) {missing}; it is not a results table "
                          "written by `hocbf run`")
    raw = copy.deepcopy(manifest["config"])
    stored = raw.get("study", {}).get("imports", []) if isinstance(raw.get("study"), dict) else []
    if stored:
        raw["study"] = {**raw["study"], "imports": []}
    hint = (f"; the run imported {list(stored)} ([study] imports in {out / results.MANIFEST}), which is not run "
            f"when drawing a run folder: add --import {' --import '.join(map(str, stored))} (a file next to "
            f"{out} or here) if you trust it" if stored else "")
    given = resolve_imports(imports, [out, out.parent, None])
    try:
        config = parse_study(raw, str(out / results.MANIFEST), imports=given)
        build_system(config)
        for cell in config.cells:
            build_barriers(config, cell)
    except ConfigError as exc:
        raise ConfigError(f"{out / results.MANIFEST} holds a study that does not load here: {exc}{hint}") from None
    return config, table


def trajectories_of(out: Path, cell: Cell) -> Arrays:
    """The rollouts of ``cell`` in ``out`` (empty if absent); a `ConfigError` for a damaged file."""
    try:
        return results.load_trajectories(out, cell.index)
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise ConfigError(f"{results.trajectory_path(out, cell.index)} (cell {cell.name!r}) is damaged "
                          f"({type(exc).__name__}: {exc}); rerun the study (or that cell with --resume after "
                          "deleting the file)") from None


def plot_run(out: Path, formats: Sequence[str] = ("png", "pdf"), imports: Sequence[str] = ()) -> list[Path]:
    """Every figure of the run in ``out`` into ``out/figures`` (``imports``: `load_run`); the written paths."""
    out = Path(out)
    formats = check_formats(formats)
    config, table = load_run(out, imports)
    figures, written = out / "figures", []
    slugs = cell_slugs(config.cells)
    with recorded(out, written):
        for cell in config.cells:
            arrays = trajectories_of(out, cell)
            if not arrays:
                continue
            name = slugs[cell.index]
            draw = plot_trajectories if _plane(config) else plot_states
            written += draw(config, cell, arrays, figures / f"trajectories-{name}", formats, table)
            if any("h" in a for a in arrays.values()):
                written += plot_h(config, cell, arrays, figures / f"h-{name}", formats)
        written += plot_safe_rate(config, table, figures / "safe-rate", formats)
    return written


#: the figures `_save` wrote inside each open `recorded` block
_JOURNALS: list[list[Path]] = []


@contextlib.contextmanager
def recorded(out: Path, written: list[Path]) -> Iterator[None]:
    """Record the figures in ``written`` (and every one `_save` wrote meanwhile) in the manifest when the block
    ends, also when it fails: every figure written is one a fresh run deletes, none a foreign file to the next."""
    journal: list[Path] = []
    _JOURNALS.append(journal)
    try:
        yield
    finally:
        _JOURNALS.remove(journal)
        if written or journal:
            results.record_figures(out, [*written, *journal])
