"""`Study.run`: for each sweep cell train the residuals, evaluate every method on the same seeded starts,
and record one row per (cell, method); results are rewritten after each cell, ``resume`` skips finished ones."""
from __future__ import annotations

import contextlib
import dataclasses
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from ..errors import ConfigError
from ..simulate import Trajectory, simulate
from . import results
from .config import Cell, StudyConfig, load_study
from .executors import Executor, make_executor
from .methods import METHODS, Training
from .progress import progress_bar
from .scene import Scene, build_scene
from .training import Trained, train, train_config


@dataclass
class CellOutcome:
    """One finished cell: its rows (one per method) and the rollouts per method for the figures."""

    cell: Cell
    rows: list[dict[str, Any]]
    trajectories: dict[str, dict[str, np.ndarray]]


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """torch on one thread for a block (the results then do not depend on ``--workers``), then restore."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def evaluation_starts(scene: Scene) -> torch.Tensor:
    """The evaluation starts ``(N, n)``: the same for every method and cell (seeded by ``evaluation.seed``)."""
    ev = scene.config.evaluation
    return scene.eval_sampler(ev.starts, torch.Generator().manual_seed(ev.seed))


def rollout(scene: Scene, policy: Callable, x0: torch.Tensor) -> Trajectory:
    """All starts ``x0: (N, n)`` of one method in one batched simulation of the real system."""
    cfg = scene.config
    with torch.no_grad():
        return simulate(scene.real, policy, x0, cfg.integration.dt, cfg.integration.steps, t0=cfg.integration.t0,
                        barriers=scene.barriers, goal=scene.goal,
                        stop_on_goal=cfg.integration.stop_on_goal and scene.goal is not None,
                        tol=cfg.evaluation.tolerance, check_start=False)


def summarize(scene: Scene, method: str, traj: Trajectory, trained: Trained | None, seconds: float) -> dict[str, Any]:
    """The row of one (cell, method): counts and rates over the rollouts ``traj``."""
    cfg, cell = scene.config, scene.cell
    min_h = traj.min_h.double()
    safe = min_h >= 0.0  # strict: any h < 0 is a collision
    tol = traj.safe_within(cfg.evaluation.tolerance)
    nominal = scene.nominal.params
    row: dict[str, Any] = {"study": cfg.name, "cell": cell.name}
    if cfg.scenarios:
        row["scenario"] = cell.scenario
    row["method"] = method
    for axis in cfg.axes:
        row[axis] = float(cell.params.get(axis, nominal[axis]))
    n = traj.batch
    row.update({
        "trajectories": n,
        "unsafe": int((~safe).sum()),
        "safe_rate": float(safe.double().mean()),
        "safe_rate_tol": float(tol.double().mean()),
        "goal_rate": float(traj.reached_goal.double().mean()) if scene.goal is not None else float("nan"),
        "min_h": float(min_h.min()),
        "median_min_h": float(min_h.quantile(0.5)),
        "qp_infeasible": int((traj.infeasible > 0).sum()),
        "qp_infeasible_steps": int(traj.infeasible.sum()),
        "mean_steps": float(traj.steps.double().mean()),
        "train_seconds": trained.seconds if trained is not None else 0.0,
        "eval_seconds": seconds,
        "residual_rmse": trained.rmse if trained is not None else float("nan"),
        "margin": float("nan") if trained is None else (trained.margin if method == "learned" else 0.0),
    })
    return row


def _arrays(traj: Trajectory) -> dict[str, np.ndarray]:
    out = {"t": traj.t.numpy(), "x": traj.x.float().numpy(), "steps": traj.steps.numpy(),
           "min_h": traj.min_h.numpy(), "reached_goal": traj.reached_goal.numpy()}
    if traj.h is not None:
        out["h"] = traj.h.float().numpy()
    return out


def run_cell(config: StudyConfig, cell: Cell, progress: bool = False) -> CellOutcome:
    """Train what the methods need, then roll every method out from the same starts; one thread, seeded."""
    with single_thread():
        torch.manual_seed(config.seed)
        scene = build_scene(config, cell)
        methods = [METHODS[m] for m in config.evaluation.methods]
        trainings: list[Training] = list(dict.fromkeys(m.training for m in methods if m.training is not None))
        bar = progress_bar(len(trainings) + len(methods), cell.name, "rollout", progress, inner=True)
        trained: dict[Training, Trained] = {}
        for training in trainings:
            bar.set_postfix_str(f"train orders={training.orders}")
            trained[training] = train(scene, training)
            bar.update()
        x0 = evaluation_starts(scene)
        rows, arrays = [], {}
        for method in methods:
            bar.set_postfix_str(method.name)
            t_res = trained.get(method.training) if method.training is not None else None
            policy = method.build(scene, t_res.residuals if t_res is not None else None)
            start = time.perf_counter()
            traj = rollout(scene, policy, x0)
            seconds = time.perf_counter() - start
            rows.append(summarize(scene, method.name, traj, t_res, seconds))
            arrays[method.name] = _arrays(traj)
            bar.update()
        bar.close()
    return CellOutcome(cell, rows, arrays)


class Study:
    """A study file made runnable: ``Study.from_file(path).run(out)`` → the results `DataFrame`."""

    def __init__(self, config: StudyConfig) -> None:
        self.config = config

    def check(self) -> None:
        """Build every cell's objects and training settings once, so that a bad plugin argument or
        ``[train]`` value fails now, naming the file, not after hours of finished cells."""
        needed = list(dict.fromkeys(METHODS[m].training for m in self.config.evaluation.methods
                                    if METHODS[m].training is not None))
        firsts = {cell.scenario: cell for cell in reversed(self.cells)}  # the first cell of each scenario
        for cell in firsts.values():
            scene = build_scene(self.config, cell)
            for training in needed:
                try:
                    train_config(scene, training)
                except ImportError:
                    raise ConfigError(f"{self.config.source}: methods {list(self.config.evaluation.methods)} need "
                                      "hocbf.learning, which is not installed") from None

    @classmethod
    def from_file(cls, path: str | Path, quick: bool = False) -> Study:
        """Load and validate ``path`` (``quick``: the smoke version), building every cell once."""
        study = cls(load_study(path, quick))
        study.check()
        return study

    @property
    def cells(self) -> tuple[Cell, ...]:
        return self.config.cells

    def default_out(self) -> Path:
        """``runs/<study name>`` (``-quick`` appended for a quick run)."""
        return Path("runs") / (self.config.name + ("-quick" if self.config.quick else ""))

    def run(self, out: str | Path | None = None, resume: bool = False, workers: int | None = None,
            progress: bool = True, executor: Executor | None = None) -> pd.DataFrame:
        """Run every cell not finished yet on ``executor`` (default: the study's ``[executor]``, with ``workers``
        local processes if given); rewrite ``OUT/results.*`` after each; return the whole table."""
        if executor is None:
            spec = self.config.executor
            executor = make_executor(spec if workers is None else dataclasses.replace(spec, kind="local",
                                                                                      workers=workers))
        elif workers is not None:
            raise ConfigError(f"give workers or executor, not both (workers={workers}, executor={executor!r})")
        out = Path(out) if out is not None else self.default_out()
        done = self._prepare(out, resume)
        todo = [c for c in self.cells if c.name not in done]
        bar = progress_bar(len(self.cells), self.config.name, "cell", progress, initial=len(self.cells) - len(todo))
        outcomes = executor.run(run_cell, self.config, todo, progress)
        try:
            for outcome in outcomes:
                results.save_trajectories(out, outcome.cell.index, outcome.trajectories)
                done[outcome.cell.name] = outcome.rows
                results.write_results(self._table(done), out)
                bar.update()
        finally:
            outcomes.close()  # a failure here stops the cells still running there
            bar.close()
        return self._table(done)

    def _prepare(self, out: Path, resume: bool) -> dict[str, list[dict[str, Any]]]:
        """Check or reset ``out``; the rows of cells already finished there (``resume``)."""
        results.prepare_folder(out)
        done: dict[str, list[dict[str, Any]]] = {}
        manifest = results.read_manifest(out)
        if resume and manifest is not None:
            if manifest.get("fingerprint") != self.config.fingerprint:
                raise ConfigError(
                    f"{out} holds results of another configuration of study {manifest.get('study')!r} "
                    f"(from {manifest.get('source')}, quick={manifest.get('quick')}); --resume continues only the "
                    "same study file and mode: pick another --out or drop --resume")
            table = results.read_results(out)
            if table is not None:
                names = {c.name for c in self.cells}
                want = set(self.config.evaluation.methods)
                for name, group in table.groupby("cell", sort=False):
                    if name in names and set(group["method"]) == want:
                        done[name] = group.to_dict("records")
        elif not resume:
            for name in (results.CSV, results.PARQUET):
                (out / name).unlink(missing_ok=True)
            shutil.rmtree(out / results.TRAJECTORIES, ignore_errors=True)
        results.write_manifest(out, self.config)
        return done

    def _table(self, done: dict[str, list[dict[str, Any]]]) -> pd.DataFrame:
        """The finished rows in sweep order, methods in the study's order."""
        order = {m: i for i, m in enumerate(self.config.evaluation.methods)}
        rows = [row for cell in self.cells if cell.name in done
                for row in sorted(done[cell.name], key=lambda r: order[r["method"]])]
        table = pd.DataFrame(rows)
        if not rows:
            return table
        for col in ("trajectories", "unsafe", "qp_infeasible", "qp_infeasible_steps"):
            table[col] = table[col].astype("int64")
        return table
