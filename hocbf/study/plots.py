"""Figures of a finished run (matplotlib, Agg; PNG + PDF): trajectories per cell and method over the
obstacles (the paper's Figs. 2-6), ``h(t)`` nominal vs learned (Fig. 7b), safe rate vs uncertainty level."""
from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402

from ..errors import ConfigError  # noqa: E402
from . import results  # noqa: E402
from .config import Cell, StudyConfig, parse_study  # noqa: E402
from .scene import build_barriers, build_system  # noqa: E402

#: the methods' colours, the same in every figure
COLORS = {"none": "tab:gray", "nominal": "tab:red", "learned": "tab:blue", "learned-nomargin": "tab:cyan",
          "learned-top": "tab:purple", "oracle": "tab:green"}
#: the methods of the h(t) figure, when they ran
H_METHODS = ("nominal", "learned", "learned-top", "oracle")


def slug(name: str) -> str:
    """A file-name-safe form of a cell name."""
    return re.sub(r"[^A-Za-z0-9.=-]+", "_", name).strip("_") or "cell"


def _save(fig: plt.Figure, path: Path, formats: Sequence[str]) -> list[Path]:
    path.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for fmt in formats:
        target = path.parent / f"{path.name}.{fmt}"
        fig.savefig(target, dpi=150, bbox_inches="tight")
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


def _limits(config: StudyConfig, arrays: dict[str, dict[str, np.ndarray]], plane: list[int]) -> tuple[tuple, tuple]:
    pts = [a["x"][..., plane].reshape(-1, 2) for a in arrays.values()]
    if config.goal is not None:
        c, w = np.asarray(config.goal.center), config.goal.half_width
        pts.append(np.stack([c - w, c + w]))
    allp = np.concatenate(pts)
    lo, hi = allp.min(0), allp.max(0)
    pad = 0.05 * (hi - lo).max() + 0.1
    lo, hi = lo - pad, hi + pad
    # the configured limits, widened where a rollout leaves them
    xlim = config.plot.xlim or (lo[0], hi[0])
    ylim = config.plot.ylim or (lo[1], hi[1])
    xlim, ylim = (min(xlim[0], lo[0]), max(xlim[1], hi[0])), (min(ylim[0], lo[1]), max(ylim[1], hi[1]))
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
            h = torch.stack([b.h(x, tt) for b in barriers], 1).min(1).values
        return h.numpy().reshape(n, n)

    fields = [field(t) for t in times]
    moving = not np.allclose(field(times[0]), field(times[0] + 10.0))
    return gx, gy, fields, moving


def _snapshot_times(config: StudyConfig, arrays: dict[str, dict[str, np.ndarray]]) -> list[float]:
    if config.plot.times is not None:
        return list(config.plot.times)
    t = next(iter(arrays.values()))["t"]
    return list(np.linspace(float(t[0]), float(t[-1]), 4))


def _draw_scene(ax: plt.Axes, config: StudyConfig, scene: tuple, xlim: tuple, ylim: tuple,
                times: list[float]) -> bool:
    """Obstacles (at each snapshot time if moving), goal and start region on ``ax``; whether obstacles move."""
    gx, gy, fields, moving = scene
    shown = fields if moving else fields[:1]
    for k, (h, t) in enumerate(zip(shown, times)):
        alpha = 0.25 + 0.5 * (k + 1) / len(shown) if moving else 0.6
        ax.contourf(gx, gy, h, levels=[-np.inf, 0.0], colors=["gold"], alpha=alpha)
        ax.contour(gx, gy, h, levels=[0.0], colors=["darkgoldenrod"], linewidths=0.8)
        if moving:
            iy, ix = np.unravel_index(np.argmin(h), h.shape)
            ax.annotate(f"t={t:g}", (gx[iy, ix], gy[iy, ix]), fontsize=6, ha="center", va="center")
    if config.goal is not None:
        c, w = config.goal.center, config.goal.half_width
        ax.add_patch(plt.Rectangle((c[0] - w, c[1] - w), 2 * w, 2 * w, color="tab:blue", alpha=0.35, lw=0))
    s = config.sampler
    if s.kind == "box" and len(s.low) == 2:
        ax.add_patch(plt.Rectangle((s.low[0], s.low[1]), s.high[0] - s.low[0], s.high[1] - s.low[1],
                                   color="tab:green", alpha=0.2, lw=0))
    ax.set_xlim(*xlim), ax.set_ylim(*ylim), ax.set_aspect("equal")
    return moving


def plot_trajectories(config: StudyConfig, cell: Cell, arrays: dict[str, dict[str, np.ndarray]],
                      path: Path, formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """One panel per method: the rollouts of ``cell`` over its obstacles (unsafe ones in red)."""
    methods = [m for m in config.evaluation.methods if m in arrays]
    plane = _plane(config)
    xlim, ylim = _limits(config, arrays, plane)
    times = _snapshot_times(config, arrays)
    cols = min(3, len(methods))
    rows = -(-len(methods) // cols)
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, (3.4 * aspect + 0.5) * rows), squeeze=False)
    dt = config.integration.dt
    scene = obstacle_fields(config, cell, xlim, ylim, times)
    for ax, method in zip(axes.flat, methods):
        a = arrays[method]
        moving = _draw_scene(ax, config, scene, xlim, ylim, times)
        safe = a["min_h"] >= 0
        for i in range(a["x"].shape[0]):
            last = int(a["steps"][i]) + 1
            xy = a["x"][i, :last][:, plane]
            ax.plot(xy[:, 0], xy[:, 1], color="tab:blue" if safe[i] else "tab:red", lw=0.7, alpha=0.8)
            ax.plot(xy[0, 0], xy[0, 1], ".", color="k", ms=2)
            if moving and i == 0:  # the first robot at the snapshot times, as in the paper's Fig. 7a
                for t in times:
                    k = int(round((t - float(a["t"][0])) / dt))
                    if 0 <= k < last:
                        ax.plot(*a["x"][i, k][plane], "*", color="k", ms=5)
        ax.set_title(f"{method}: {int(safe.sum())}/{len(safe)} safe", fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(methods):]:
        ax.axis("off")
    fig.suptitle(f"{config.name} — {cell.name}", fontsize=10)
    return _save(fig, path, formats)


def h_starts(config: StudyConfig, arrays: dict[str, dict[str, np.ndarray]]) -> list[int]:
    """The starts of the h(t) figure: the first ``plot.h_starts`` that are unsafe under ``nominal``
    (the informative ones), else the first ones."""
    n, first = config.plot.h_starts, next(iter(arrays.values()))
    if "nominal" in arrays:
        unsafe = np.flatnonzero(arrays["nominal"]["min_h"] < 0)
        if len(unsafe):
            return unsafe[:n].tolist()
    return list(range(min(n, first["x"].shape[0])))


def plot_h(config: StudyConfig, cell: Cell, arrays: dict[str, dict[str, np.ndarray]], path: Path,
           formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """``min_i h_i(t)`` nominal vs learned along a few starts (`h_starts`), each until it reaches the goal;
    symmetric-log axis so that the dip below zero stays visible."""
    methods = [m for m in H_METHODS if m in arrays and "h" in arrays[m]]
    starts = h_starts(config, arrays)
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    styles = ["-", "--", ":", "-."]
    for method in methods:
        a = arrays[method]
        for k, i in enumerate(starts):
            last = int(a["steps"][i]) + 1
            ax.plot(a["t"][:last], a["h"][i, :last].min(-1), styles[k % len(styles)], color=COLORS.get(method),
                    lw=1.0, label=method if k == 0 else None)
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_yscale("symlog", linthresh=0.05)
    ax.set_xlabel("t"), ax.set_ylabel("min h")
    ax.set_title(f"{config.name} — {cell.name}: h along start(s) {starts}", fontsize=9)
    ax.legend(fontsize=7)
    return _save(fig, path, formats)


def plot_safe_rate(config: StudyConfig, table: pd.DataFrame, path: Path,
                   formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """Safe rate (strict, solid; within tolerance, dotted) per method against the swept parameter
    (one panel per scenario), or grouped bars per cell when the cells change different parameters."""
    methods = [m for m in config.evaluation.methods if m in set(table["method"])]
    scenarios = list(dict.fromkeys(table["scenario"])) if "scenario" in table else [None]
    axis = config.axes[0] if len(config.axes) == 1 else None
    line = axis is not None and table[axis].nunique() > 1
    fig, axes = plt.subplots(1, len(scenarios), figsize=(4.5 * len(scenarios), 3.3), squeeze=False)
    for ax, scenario in zip(axes.flat, scenarios):
        part = table if scenario is None else table[table["scenario"] == scenario]
        if line:
            for method in methods:
                rows = part[part["method"] == method].sort_values(axis)
                ax.plot(rows[axis], rows["safe_rate"], "o-", color=COLORS.get(method), label=method, ms=3)
                ax.plot(rows[axis], rows["safe_rate_tol"], ":", color=COLORS.get(method), lw=0.8)
            ax.set_xlabel(f"real {axis} (nominal {build_system(config).params[axis]:g})")
        else:
            cells = list(dict.fromkeys(part["cell"]))
            width = 0.8 / max(1, len(methods))
            for k, method in enumerate(methods):
                rows = part[part["method"] == method].set_index("cell").reindex(cells)
                ax.bar(np.arange(len(cells)) + k * width, rows["safe_rate"], width, color=COLORS.get(method),
                       label=method)
            ax.set_xticks(np.arange(len(cells)) + 0.4 - width / 2, cells, fontsize=7)
        ax.set_ylim(-0.03, 1.03)
        ax.set_ylabel("safe rate")
        ax.set_title(scenario or config.name, fontsize=9)
    axes.flat[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    return _save(fig, path, formats)


def plot_run(out: Path, formats: Sequence[str] = ("png", "pdf")) -> list[Path]:
    """Every figure of the run in ``out`` into ``out/figures``; the written paths."""
    out = Path(out)
    manifest = results.read_manifest(out)
    table = results.read_results(out)
    if manifest is None or table is None or table.empty:
        raise ConfigError(f"{out} holds no finished run (no study.json or results.parquet): run `hocbf run` first")
    config = parse_study(manifest["config"], manifest.get("source", str(out)))
    figures, written = out / "figures", []
    for cell in config.cells:
        arrays = results.load_trajectories(out, cell.index)
        if not arrays:
            continue
        written += plot_trajectories(config, cell, arrays, figures / f"trajectories-{slug(cell.name)}", formats)
        if any(m in arrays for m in H_METHODS):
            written += plot_h(config, cell, arrays, figures / f"h-{slug(cell.name)}", formats)
    written += plot_safe_rate(config, table, figures / "safe-rate", formats)
    results.record_figures(out, written)  # a fresh run deletes them
    return written
