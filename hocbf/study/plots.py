"""Figures of a finished run (matplotlib, Agg; PNG + PDF): trajectories per cell and method over the
obstacles (the paper's Figs. 2-6), ``h(t)`` per method (Fig. 7b), safe rate vs uncertainty level; the
style (palette, labels, fonts) is `hocbf.study.style`."""
from __future__ import annotations

import re
import zipfile
from collections.abc import Sequence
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
    path.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for fmt in formats:
        target = path.parent / f"{path.name}.{fmt}"
        fig.savefig(target, bbox_inches="tight")
        written.append(target)
    plt.close(fig)
    return written


def _plane(config: StudyConfig) -> list[int]:
    """The two state entries drawn as the plane (the goal's position, else the sampler's, else 0 and 1)."""
    if config.goal is not None and len(config.goal.position) == 2:
        return list(config.goal.position)
    if config.sampler.kind == "box" and len(config.sampler.position) == 2:
        return list(config.sampler.position)
    return [0, 1]


def _limits(config: StudyConfig, arrays: Arrays, plane: list[int]) -> tuple[tuple, tuple]:
    """The plotted window: ``[plot] xlim/ylim`` exactly where set, else the rollouts and the goal, padded."""
    pts = [a["x"][..., plane].reshape(-1, 2) for a in arrays.values()]
    if config.goal is not None:
        c, w = np.asarray(config.goal.center), config.goal.half_width
        pts.append(np.stack([c - w, c + w]))
    allp = np.concatenate(pts)
    allp = allp[np.isfinite(allp).all(1)]
    lo, hi = (allp.min(0), allp.max(0)) if len(allp) else (np.zeros(2), np.ones(2))
    pad = 0.05 * (hi - lo).max() + 0.1
    lo, hi = lo - pad, hi + pad
    xlim = config.plot.xlim or (lo[0], hi[0])
    ylim = config.plot.ylim or (lo[1], hi[1])
    return (float(xlim[0]), float(xlim[1])), (float(ylim[0]), float(ylim[1]))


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
    if s.kind == "box" and len(s.low) == 2:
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
    if config.sampler.kind == "box" and len(config.sampler.low) == 2:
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


def plot_trajectories(config: StudyConfig, cell: Cell, arrays: Arrays, path: Path,
                      formats: Sequence[str] = ("png", "pdf"), table: pd.DataFrame | None = None) -> list[Path]:
    """One panel per method: the rollouts of ``cell`` over its obstacles (unsafe ones in vermillion, their
    first violation marked), equal aspect within the study's ``[plot]`` limits."""
    methods = [m for m in config.evaluation.methods if m in arrays]
    plane = _plane(config)
    system = build_system(config)
    xlim, ylim = _limits(config, arrays, plane)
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
                outside += int(np.any((xy[:, 0] < xlim[0]) | (xy[:, 0] > xlim[1]) |
                                      (xy[:, 1] < ylim[0]) | (xy[:, 1] > ylim[1])))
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
        for ax in axes[-1, :]:
            ax.set_xlabel(st.state_label(system, plane[0]))
        for ax in axes[:, 0]:
            ax.set_ylabel(st.state_label(system, plane[1]))
        for ax in list(axes.flat)[len(methods):]:
            ax.axis("off")
        n = arrays[methods[0]]["x"].shape[0]
        note = (f"\n{outside} of the {n * len(methods)} rollouts leave the plotted window ([plot] xlim, ylim)"
                if outside else "")
        fig.suptitle(f"{config.name} — {cell.name}: {n} starts per method{note}")
        fig.legend(handles=_scene_legend(config, times, moving, any_violation), loc="outside lower center",
                   ncol=min(3, 8), frameon=False)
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
    with st.figure_style():
        fig, axes = plt.subplots(1, len(starts), figsize=(4.2 * len(starts), 3.6), squeeze=False, sharey=True,
                                 layout="constrained")
        lo, hi = 0.0, LINTHRESH
        for ax, i in zip(axes.flat, starts):
            for k, method in enumerate(methods):
                a, s = arrays[method], st.method_style(method, k)
                last = int(a["steps"][i]) + 1
                h = a["h"][i, :last].min(-1)
                lo, hi = min(lo, float(h.min())), max(hi, float(h.max()))
                # the wide, pale curves underneath: a method that coincides with another stays visible
                ax.plot(a["t"][:last], h, color=s["color"], ls=s["ls"], lw=2.6 - 0.35 * k, alpha=0.9,
                        label=method, zorder=2 + k)
                j = first_violation(a, i)
                if j is not None:
                    ax.plot(a["t"][j], h[j], "X", color=s["color"], mec="k", mew=0.6, ms=7, zorder=10)
            ax.axhline(0.0, color="k", lw=0.8, zorder=1)
            ax.set_title(f"start {i}")
            ax.set_xlabel(st.TIME_LABEL)
        for ax in axes.flat:
            ax.set_yscale("symlog", linthresh=LINTHRESH, linscale=0.6)
            ax.yaxis.set_major_locator(FixedLocator(_symlog_ticks(lo, hi)))
            ax.yaxis.set_minor_locator(NullLocator())
            ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            ax.set_ylim(1.4 * lo if lo < -LINTHRESH else -1.4 * LINTHRESH, 1.6 * hi)
        axes[0, 0].set_ylabel("h(x(t), t) = min over barriers")
        note = f"; {', '.join(missing)}: h not recorded" if missing else ""
        fig.suptitle(f"{config.name} — {cell.name}: h along starts unsafe under nominal (X: first h < 0){note}")
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside right center", frameon=False)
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
    if "safe_rate_tol" in table:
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
                        ax.plot(rows[axis] + dx, rows[col], color=s["color"], ls=s["ls"], marker=s["marker"],
                                ms=5, lw=1.5, mfc="white" if k % 2 else s["color"], label=method)
                    nominal = build_system(config).params.get(axis)  # a plant.* or train.* axis has none
                    ax.set_xlabel(axis if nominal is None else f"real {axis} (nominal {nominal:g})")
                else:
                    cells = list(dict.fromkeys(part["cell"]))
                    width = 0.8 / max(1, len(methods))
                    for k, method in enumerate(methods):
                        s = st.method_style(method, k)
                        rows = part[part["method"] == method].set_index("cell").reindex(cells)
                        ax.bar(np.arange(len(cells)) + k * width, rows[col], width, color=s["color"],
                               label=method, edgecolor="k", lw=0.4)
                    ax.set_xticks(np.arange(len(cells)) + 0.4 - width / 2, cells, rotation=20, ha="right")
                    ax.set_xlabel("sweep cell")
                ax.set_ylim(-0.04, 1.04)
                ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: st.percent(v)))
                ax.set_title(f"{scenario + ': ' if scenario else ''}{what}")
                if c == 0:
                    ax.set_ylabel("safe rate (share of starts)")
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside right center", frameon=False, title="method")
        fig.suptitle(f"{config.name}: safe rate per method")
        return _save(fig, path, formats)


def load_run(out: Path) -> tuple[StudyConfig, pd.DataFrame]:
    """The study and the results table of the run in ``out``; a `ConfigError` that names the broken file."""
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
    try:
        config = parse_study(manifest["config"], str(out / results.MANIFEST))
    except ConfigError as exc:
        raise ConfigError(f"{out / results.MANIFEST} holds a study that no longer loads: {exc}") from None
    return config, table


def trajectories_of(out: Path, cell: Cell) -> Arrays:
    """The rollouts of ``cell`` in ``out`` (empty if absent); a `ConfigError` for a damaged file."""
    try:
        return results.load_trajectories(out, cell.index)
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise ConfigError(f"{results.trajectory_path(out, cell.index)} (cell {cell.name!r}) is damaged "
                          f"({type(exc).__name__}: {exc}); rerun the study (or that cell with --resume after "
                          "deleting the file)") from None


def plot_run(out: Path, formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """Every figure of the run in ``out`` into ``out/figures``; the written paths."""
    out = Path(out)
    formats = check_formats(formats)
    config, table = load_run(out)
    figures, written = out / "figures", []
    slugs = cell_slugs(config.cells)
    for cell in config.cells:
        arrays = trajectories_of(out, cell)
        if not arrays:
            continue
        name = slugs[cell.index]
        written += plot_trajectories(config, cell, arrays, figures / f"trajectories-{name}", formats, table)
        if any("h" in a for a in arrays.values()):
            written += plot_h(config, cell, arrays, figures / f"h-{name}", formats)
    written += plot_safe_rate(config, table, figures / "safe-rate", formats)
    results.record_figures(out, written)  # a fresh run deletes them
    return written
