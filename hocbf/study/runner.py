"""`Study.run`: for each sweep cell train the residuals, evaluate every method on the same seeded starts,
and record one row per (cell, method); results are rewritten after each cell, ``resume`` skips finished ones.
A cell that raises is recorded as failed (``status``, ``error``) and the others still run."""
from __future__ import annotations

import contextlib
import dataclasses
import time
import traceback
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from ..errors import ConfigError, HocbfError
from ..plant import simulate_plant
from ..simulate import Trajectory, barrier_values, simulate
from . import executors, folder, provenance, results
from .config import Cell, StudyConfig, load_study
from .executors import Executor, make_executor
from .interrupt import graceful_stop
from .methods import METHODS, Training
from .plants import NO_MODEL, axis_value
from .progress import progress_bar
from .scene import Scene, build_scene
from .training import Trained, train, train_config


#: the ``status`` of a row whose cell finished, and of one whose cell raised (its ``error`` says what)
OK, FAILED = "ok", "failed"
class PlantLostWarning(UserWarning):
    """A plant lost rollouts partway (NaN/inf, an unstable engine step): they are marked, the study goes on."""


#: the integer columns of the table (nullable where a cell failed)
COUNTS = ("trajectories", "unsafe", "qp_infeasible", "qp_infeasible_steps")
#: the measured columns of a row, in order (blank in a failed cell's rows)
MEASURES = ("trajectories", "unsafe", "safe_rate", "safe_rate_tol", "goal_rate", "min_h", "median_min_h",
            "qp_infeasible", "qp_infeasible_steps", "mean_steps", "train_seconds", "eval_seconds", "residual_rmse",
            "margin", "margin_n", "margin_coverage", "margin_coverage_achieved", "margin_exceeded", "diff_window")


@dataclass
class CellOutcome:
    """One finished cell: its rows (one per method) and the rollouts per method for the figures (none if failed)."""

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
    """All starts ``x0: (N, n)`` of one method in one batched rollout on the cell's plant (a study without
    ``[plant]``: `simulate` of the real system, which is the model plant's rollout)."""
    cfg = scene.config
    plant = scene.plant if cfg.plant is not None else None
    with torch.no_grad():
        return (simulate if plant is None else simulate_plant)(
            scene.real if plant is None else plant, policy, x0, cfg.integration.dt, cfg.integration.steps,
            t0=cfg.integration.t0, barriers=scene.barriers, goal=scene.goal,
            stop_on_goal=cfg.integration.stop_on_goal and scene.goal is not None,
            tol=cfg.evaluation.tolerance, check_start=False)


def summarize(scene: Scene, method: str, traj: Trajectory, trained: Trained | None, seconds: float) -> dict[str, Any]:
    """The row of one (cell, method): counts and rates over the rollouts ``traj``."""
    cfg, cell = scene.config, scene.cell
    min_h = traj.min_h.double()
    safe = min_h >= 0.0  # strict: any h < 0 is a collision
    tol = traj.safe_within(cfg.evaluation.tolerance)
    lost = getattr(traj, "nonfinite", None)
    if lost is not None and bool(lost.any()):  # a rollout the plant lost is neither safe nor unsafe: not counted
        kept = ~lost.to(torch.bool)
        min_h, safe, tol = min_h[kept], safe[kept], tol[kept]
    row = _key_columns(cfg, cell, method)
    for axis in cfg.axes:
        row[axis] = axis_value(cfg, cell, axis, scene.nominal.params)
    n = traj.batch
    row.update({
        "trajectories": n,
        "unsafe": int((~safe).sum()),
        "safe_rate": float(safe.double().mean()) if len(safe) else float("nan"),
        "safe_rate_tol": float(tol.double().mean()) if len(tol) else float("nan"),
        "goal_rate": float(traj.reached_goal.double().mean()) if scene.goal is not None else float("nan"),
        "min_h": float(min_h.min()) if len(min_h) else float("nan"),
        "median_min_h": float(min_h.quantile(0.5)) if len(min_h) else float("nan"),
        "qp_infeasible": int((traj.infeasible > 0).sum()),
        "qp_infeasible_steps": int(traj.infeasible.sum()),
        "mean_steps": float(traj.steps.double().mean()),
        "train_seconds": trained.seconds if trained is not None else 0.0,
        "eval_seconds": seconds,
        "residual_rmse": trained.rmse if trained is not None else float("nan"),
        "margin": float("nan") if trained is None else (trained.margin if method == "learned" else 0.0),
        # the conformal margin's held-out count and coverage, asked for and achieved (issue: n too small for q),
        # and the fraction of held-out rows whose constraint error exceeds it
        **{key: getattr(trained, attr) if trained is not None and method == "learned" else float("nan")
           for key, attr in (("margin_n", "margin_n"), ("margin_coverage", "coverage"),
                             ("margin_coverage_achieved", "coverage_achieved"), ("margin_exceeded", "exceeded"))},
        "diff_window": trained.diff_window if trained is not None else float("nan"),
        "status": OK, "error": "",
    })
    if cfg.plant is not None:  # plant studies only: the other tables stay as they were
        row.update(nonfinite=int(lost.sum()) if lost is not None else 0, note="")
        if row["nonfinite"]:
            row["note"] = lost_note(scene, lost)
    return row


def lost_note(scene: Scene, lost: torch.Tensor) -> str:
    """What the ``note`` column says of rollouts the plant lost (``lost: (N,)`` bool)."""
    starts = torch.nonzero(lost).flatten().tolist()
    return (f"plant {scene.plant.name!r} lost {len(starts)} of {len(lost)} rollouts partway (state NaN/inf or an "
            f"unstable engine step) at starts {starts}: each is frozen at its last finite state and counted "
            "neither safe nor unsafe (the rates are over the others)")


def no_model_row(scene: Scene, method: str) -> dict[str, Any]:
    """The row of a method that cannot run on ``scene``'s plant (``oracle`` without a model): ``note`` says why."""
    cfg, cell = scene.config, scene.cell
    row = {**_key_columns(cfg, cell, method), **{a: axis_value(cfg, cell, a) for a in cfg.axes},
           **dict.fromkeys(MEASURES, float("nan")), "nonfinite": 0, "status": OK, "error": "",
           "note": NO_MODEL.format(name=scene.plant.name)}
    row["trajectories"] = 0
    return row


def _key_columns(config: StudyConfig, cell: Cell, method: str) -> dict[str, Any]:
    """The identifying columns of a row: study, cell, scenario, method and the swept values of the cell."""
    row: dict[str, Any] = {"study": config.name, "cell": cell.name}
    if config.scenarios:
        row["scenario"] = cell.scenario
    row["method"] = method
    return row


def failed_outcome(config: StudyConfig, cell: Cell, exc: BaseException) -> CellOutcome:
    """The rows of a cell that raised ``exc``: one per method, ``status = "failed"``, the error and where."""
    frame = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
    where = f" (at {Path(frame[0].filename).name}:{frame[0].lineno} in {frame[0].name})" if frame else ""
    error = f"{type(exc).__name__}: {exc}{where}"
    rows = [{**_key_columns(config, cell, m), **{a: axis_value(config, cell, a) for a in config.axes},
             **dict.fromkeys(MEASURES, float("nan")), "status": FAILED, "error": error}
            for m in config.evaluation.methods]
    return CellOutcome(cell, rows, {})


def run_cell_or_fail(config: StudyConfig, cell: Cell, progress: bool = False) -> CellOutcome:
    """`run_cell`, or the failed rows of ``cell`` when it raises, calls ``sys.exit()`` (`SystemExit`: a plugin
    ending the process would end the run with cells missing and exit 0) or, in a worker process (which ignores
    SIGINT, so its code raised it), `KeyboardInterrupt`. In the driver's process an interrupt propagates: the
    user stops the run (the cell is not recorded; ``--resume`` runs it)."""
    try:
        return run_cell(config, cell, progress)
    except Exception as exc:
        return failed_outcome(config, cell, exc)
    except SystemExit as exc:
        return failed_outcome(config, cell, _called("sys.exit", exc))
    except KeyboardInterrupt as exc:
        if not executors.in_worker():
            raise
        return failed_outcome(config, cell, _called("KeyboardInterrupt", exc))


def _called(what: str, exc: BaseException) -> BaseException:
    """``exc`` with a message saying the cell's own code raised it (the traceback kept, for where)."""
    code = f"({exc.code!r})" if isinstance(exc, SystemExit) else ""
    named = RuntimeError(f"the cell's code raised {type(exc).__name__}{code} ({what}, e.g. in a plugin): "
                         "the cell is failed, the others run")
    return named.with_traceback(exc.__traceback__)


def _arrays(traj: Trajectory) -> dict[str, np.ndarray]:
    out = {"t": traj.t.numpy(), "x": traj.x.float().numpy(), "steps": traj.steps.numpy(),
           "min_h": traj.min_h.numpy(), "reached_goal": traj.reached_goal.numpy()}
    if traj.h is not None:
        out["h"] = traj.h.float().numpy()
    if getattr(traj, "nonfinite", None) is not None:
        out["nonfinite"] = traj.nonfinite.numpy()  # rollouts the plant lost (hocbf render says so)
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
            if method.name == "oracle" and scene.plant is not None and scene.plant.model is None:
                rows.append(no_model_row(scene, method.name))
                bar.update()
                continue
            t_res = trained.get(method.training) if method.training is not None else None
            policy = method.build(scene, t_res.residuals if t_res is not None else None)
            start = time.perf_counter()
            traj = rollout(scene, policy, x0)
            seconds = time.perf_counter() - start
            rows.append(summarize(scene, method.name, traj, t_res, seconds))
            arrays[method.name] = _arrays(traj)
            if rows[-1].get("nonfinite"):  # the study goes on; the row's note says the same
                warnings.warn(f"{config.name}: cell {cell.name!r}, method {method.name!r}: {rows[-1]['note']}",
                              PlantLostWarning, stacklevel=2)
            bar.update()
        bar.close()
        judge_trust(config, cell, rows, trained, methods)
    return CellOutcome(cell, rows, arrays)


def judge_trust(config: StudyConfig, cell: Cell, rows: list[dict[str, Any]], trained: dict[Training, Trained],
                methods: list[Any]) -> None:
    """The ``trust`` column of each learned row (``"ok"`` or the failed checks), and a `LearningWarning`
    naming the case for each learned method that failed one (`hocbf.learning.trust`)."""
    from ..learning.trust import rollout_findings, summary, warn

    nominal = next((r for r in rows if r["method"] == "nominal"), None)
    oracle = next((r for r in rows if r["method"] == "oracle"), None)
    for method, row in zip(methods, rows):
        row["trust"] = ""
        if method.training is None or method.training not in trained:
            continue
        found = list(trained[method.training].findings)
        if nominal is not None:
            found += rollout_findings(row, nominal, oracle)
        row["trust"] = summary(found)
        warn(f"{config.name}: cell {cell.name!r}, method {method.name!r}", found)


class Study:
    """A study file made runnable: ``Study.from_file(path).run(out)`` → the results `DataFrame`."""

    def __init__(self, config: StudyConfig) -> None:
        self.config = config

    def check(self) -> None:
        """Build every cell's objects, evaluate its real dynamics at the evaluation starts, and the training
        settings once, so that a bad plugin argument, ``[train]`` value or cell parameter fails now, naming
        the file, the cell and its keys, not after hours of finished cells; warn of a cell whose every
        evaluation start is inside an obstacle."""
        folder.check_name(self.config.name, self.config.source)
        needed = list(dict.fromkeys(METHODS[m].training for m in self.config.evaluation.methods
                                    if METHODS[m].training is not None))
        checked: set[str | None] = set()
        for cell in self.cells:
            scene = build_scene(self.config, cell)
            self._check_cell(scene)
            if cell.scenario in checked:
                continue
            checked.add(cell.scenario)
            for training in needed:
                train_config(scene, training)

    def _check_cell(self, scene: Scene) -> None:
        """The real system of the cell gives finite dynamics at the starts; not every start is unsafe."""
        cfg, cell = self.config, scene.cell
        keys = ", ".join(f"{k} = {v!r}" for k, v in cell.params.items()) or "no parameter changed"
        where = f"{cfg.source}: sweep cell {cell.name!r} ({keys})"
        try:
            with torch.no_grad():
                x0 = evaluation_starts(scene)
                t0 = torch.full((x0.shape[0],), cfg.integration.t0, dtype=x0.dtype)
                u0 = torch.zeros(x0.shape[0], scene.real.control_dim, dtype=x0.dtype)
                dx = scene.real.dynamics(x0, t0, u0)
                h0 = barrier_values(scene.barriers, x0, t0)  # (N, rows): a vector barrier gives several
        except HocbfError as exc:
            raise ConfigError(f"{where}: {type(exc).__name__}: {exc}") from exc
        except Exception as exc:  # a plugin's own arithmetic (L = 0: ZeroDivisionError)
            raise ConfigError(f"{where}: the real system fails: {type(exc).__name__}: {exc}") from exc
        if not torch.isfinite(dx).all():
            raise ConfigError(f"{where}: the real system's dynamics are not finite at the evaluation starts")
        inside = (h0 < 0).any(1)
        if bool(inside.all()):
            labels = [s.label for s in cfg.barriers_of(cell)]
            warnings.warn(f"{where}: every one of the {len(inside)} evaluation starts is inside an obstacle "
                          f"({', '.join(labels)}: h < 0 at t0); every method will count them unsafe: move "
                          "[sampler] or the barriers", stacklevel=3)

    @classmethod
    def from_file(cls, path: str | Path, quick: bool = False) -> Study:
        """Load and validate ``path`` (``quick``: the smoke version), building every cell once."""
        study = cls(load_study(path, quick))
        study.check()
        return study

    @property
    def cells(self) -> tuple[Cell, ...]:
        return self.config.cells

    def default_out(self, root: str | Path = "runs") -> Path:
        """``runs/<study name>`` (``-quick`` appended for a quick run); never outside ``root``."""
        folder.check_name(self.config.name, self.config.source)
        return folder.inside(Path(root), Path(root) / (self.config.name + ("-quick" if self.config.quick else "")))

    def run(self, out: str | Path | None = None, resume: bool = False, workers: int | None = None,
            progress: bool = True, executor: Executor | None = None, overwrite: bool = False,
            force: bool = False) -> pd.DataFrame:
        """Run every cell not finished yet on ``executor`` (default: the study's ``[executor]``, with ``workers``
        local processes if given); rewrite ``OUT/results.*`` after each; return the whole table.

        ``OUT`` must be new, empty, or hold this study's files only (``overwrite``: write there anyway); one
        run at a time. SIGINT/SIGTERM: the running cells finish and are kept, then `KeyboardInterrupt`.
        ``resume`` is refused where the code the run imports (hocbf, plugins, ``imports``) or a file its tables
        name (a policy zip) changed since the finished cells ran; ``force`` resumes anyway, saying what changed."""
        if executor is None:
            spec = self.config.executor
            executor = make_executor(spec if workers is None else dataclasses.replace(spec, kind="local",
                                                                                      workers=workers))
        elif workers is not None:
            raise ConfigError(f"give workers or executor, not both (workers={workers}, executor={executor!r})")
        if isinstance(out, str) and not out.strip():
            raise ConfigError(f"--out {out!r} is empty: give a folder, or leave --out out for "
                              f"{self.default_out()}")
        out = Path(out) if out is not None else self.default_out()
        folder.claim(out, self.config.name, resume, overwrite)  # refused: before anything is written there
        results.prepare_folder(out)
        cost = results.RunCost()
        with folder.locked(out), graceful_stop() as stop:
            done = self._prepare(out, resume, overwrite, force)
            todo = [c for c in self.cells if c.name not in done]
            bar = progress_bar(len(self.cells), self.config.name, "cell", progress,
                               initial=len(self.cells) - len(todo))
            outcomes = executor.run(run_cell_or_fail, self.config, todo, progress, stop=stop)
            try:
                for outcome in outcomes:
                    if outcome.trajectories:
                        results.save_trajectories(out, outcome.cell.index, outcome.trajectories)
                    else:
                        results.trajectory_path(out, outcome.cell.index).unlink(missing_ok=True)
                        warnings.warn(f"{self.config.name}: cell {outcome.cell.name!r} failed: "
                                      f"{outcome.rows[0]['error']}", stacklevel=2)
                    done[outcome.cell.name] = outcome.rows
                    results.write_results(self._table(done), out)
                    bar.update()
            finally:
                outcomes.close()  # a failure here stops the cells still running there
                bar.close()
            if stop.is_set():
                raise KeyboardInterrupt
            cost.record(out, cells=len(todo), resumed=len(todo) < len(self.cells))
        return self._table(done)

    def _prepare(self, out: Path, resume: bool, overwrite: bool,
                 force: bool = False) -> dict[str, list[dict[str, Any]]]:
        """Check ``out`` is ours, then continue it (``resume``) or delete what the last run there wrote; the rows
        of the cells already finished."""
        manifest = folder.claim(out, self.config.name, resume, overwrite)
        done: dict[str, list[dict[str, Any]]] = {}
        figures: list[str] = []
        if resume and manifest is not None:
            if not self._same_results(manifest):
                raise ConfigError(
                    f"{out} holds results of another configuration of study {manifest.get('study')!r} "
                    f"(from {manifest.get('source')}, quick={manifest.get('quick')}); --resume continues only the "
                    "same study file and mode: pick another --out or drop --resume")
            changed = provenance.input_differences(manifest, self.config)
            if changed and not force:
                raise ConfigError(f"{out}: --resume refused: the code or files this run reads changed since its "
                                  f"finished cells ran: {'; '.join(changed)}. The finished cells would mix with "
                                  "cells of other code: drop --resume (a fresh run), or add --force to resume anyway")
            if changed:
                warnings.warn(f"{out}: --resume --force: resuming across a change ({'; '.join(changed)}); the "
                              "finished cells keep their results", stacklevel=3)
            table = results.read_results(out)
            if table is not None:
                names = {c.name for c in self.cells}
                want = set(self.config.evaluation.methods)
                for name, group in table.groupby("cell", sort=False):
                    ok = "status" not in group or (group["status"] == OK).all()
                    if name in names and set(group["method"]) == want and ok:
                        done[name] = group.to_dict("records")
            figures = [f for f in manifest.get("figures", []) if isinstance(f, str)]
        else:
            folder.clean(out, manifest)
        results.write_manifest(out, self.config, figures)
        return done

    def _same_results(self, manifest: dict[str, Any]) -> bool:
        """Whether ``manifest`` describes a run of this configuration (``study.description`` aside)."""
        if manifest.get("fingerprint") == self.config.fingerprint:
            return True
        raw = manifest.get("config")
        if not isinstance(raw, dict) or manifest.get("quick") != self.config.quick:
            return False
        return _results_key(dataclasses.replace(self.config, raw=raw)) == _results_key(self.config)

    def _table(self, done: dict[str, list[dict[str, Any]]]) -> pd.DataFrame:
        """The finished rows in sweep order, methods in the study's order."""
        order = {m: i for i, m in enumerate(self.config.evaluation.methods)}
        rows = [row for cell in self.cells if cell.name in done
                for row in sorted(done[cell.name], key=lambda r: order[r["method"]])]
        table = pd.DataFrame(rows)
        if not rows:
            return table
        for col in COUNTS:
            if col in table:
                table[col] = table[col].astype("int64" if table[col].notna().all() else "Int64")
        tail = [c for c in ("status", "error") if c in table]
        return table[[c for c in table.columns if c not in tail] + tail]


def _results_key(config: StudyConfig) -> str:
    """The fingerprint of ``config`` without what changes no number: ``study.description``, ``[plot]``, and
    ``[quick]`` in a run that is not quick."""
    raw = {k: v for k, v in config.raw.items() if k != "plot" and (config.quick or k != "quick")}
    if isinstance(raw.get("study"), dict):
        raw["study"] = {k: v for k, v in raw["study"].items() if k != "description"}
    return dataclasses.replace(config, raw=raw).fingerprint
