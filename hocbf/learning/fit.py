"""`fit_log`: learn the residuals from a real robot's log (``t, x…, u…``), no simulator needed.

The log is a table with one row per sample: time, the state and the control held from that
sample to the next (zero-order hold). An optional run column separates recordings. The
targets come from `differentiate`, the fit from the same `fit_residual` as simulated training,
and the held-out runs (or, for a single run, held-out segments) give the RMSE and the margin.
"""
from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from hocbf.barrier import Barrier
from hocbf.chain import HOCBF
from hocbf.errors import ConfigError, LogError
from hocbf.output_path import writable_file
from hocbf.safety_filter import SafetyFilter
from hocbf.system import System

from .buffer import ReplayBuffer
from .checkpoint import save_residuals
from .history import history_rows
from .targets import Targets, differentiate
from .trainer import TrainConfig, finish, fit_residual, new_residual, set_trust_level, training_context
from .trust import LearningWarning, model_checks, model_findings, warn

if TYPE_CHECKING:
    import pandas as pd


#: a log's value above this in size is refused: its square (or its product with
#: g(x) up to 1e4) overflows float64
HUGE = math.sqrt(np.finfo(np.float64).max) / 1e4
#: a logged time step off from the nominal model's by more than this factor either way warns about its units
TIME_UNITS_FACTOR = 100.0


@dataclass
class Log:
    """A parsed log: ``t: (N,)``, ``x: (N, n)``, ``u: (N, m)``, ``run: (N,)`` (runs contiguous, time increasing)."""

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    run: np.ndarray


def column_names(system: System, state: Sequence[str] | None = None,
                 control: Sequence[str] | None = None) -> tuple[list[str], list[str]]:
    """State and control column names: given, else the system's ``state_names``/``control_names``, else ``x0…``."""
    n, m = system.state_dim, system.control_dim
    state = list(state) if state is not None else list(getattr(system, "state_names", None) or
                                                        [f"x{i}" for i in range(n)])
    control = list(control) if control is not None else list(getattr(system, "control_names", None) or
                                                             [f"u{j}" for j in range(m)])
    if len(state) != n or len(control) != m:
        raise ConfigError(f"{system.name} needs {n} state and {m} control column names, got {state} and {control}")
    return state, control


def read_log(log: str | os.PathLike | pd.DataFrame, system: System, *, time: str = "t",
             state: Sequence[str] | None = None, control: Sequence[str] | None = None,
             run: str | None = "run") -> Log:
    """Parse and check a log (CSV, parquet or a DataFrame); a malformed one raises `LogError` naming the row and column.

    ``run`` names the optional column of recording ids (absent: one run).
    """
    import pandas as pd

    if isinstance(log, pd.DataFrame):
        df, where = log, "the log"
    elif not isinstance(log, (str, os.PathLike)):
        raise LogError(f"a log is the path of a CSV/parquet file or a pandas DataFrame, got {type(log).__name__}")
    else:
        path = Path(log)
        where = str(path)
        if not path.is_file():
            raise LogError(f"no log file at {path}")
        try:
            df = pd.read_parquet(path) if path.suffix in (".parquet", ".pq") else pd.read_csv(path)
        except Exception as exc:
            raise LogError(f"{path} is not a readable CSV/parquet table: {exc}") from exc
    state, control = column_names(system, state, control)
    needed = [time, *state, *control]
    missing = [c for c in needed if c not in df.columns]
    if missing:
        raise LogError(f"{where}: lacks column(s) {missing}; it has {list(df.columns)} (name them with "
                       f"time=, state=, control=; the defaults are {needed})")
    repeated = sorted({c for c in [*needed, run] if list(df.columns).count(c) > 1})
    if repeated:
        raise LogError(f"{where}: column(s) {repeated} appear more than once; keep one of each")
    if len(df) == 0:
        raise LogError(f"{where}: has no rows")
    values = {}
    for c in needed:
        _check_dtype(df[c], c, where)
        try:
            col = pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=np.float64)
        except (TypeError, ValueError):  # cells that are not even text (nested objects)
            col = np.array([np.nan if not isinstance(v, (int, float)) else v for v in df[c]], dtype=np.float64)
        bad = ~np.isfinite(col)
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            value = df[c].iloc[i]
            shown = repr(value) if isinstance(value, str) else str(value)
            raise LogError(f"{where}: row {i} column {c!r} is {shown}: every t, x, u must be a finite "
                           f"number ({int(bad.sum())} such row(s) in that column)")
        huge = np.abs(col) > HUGE
        if huge.any():
            i = int(np.nonzero(huge)[0][0])
            kind = "time" if c == time else "state" if c in state else "input"
            raise LogError(f"{where}: row {i} column {c!r} ({kind}) is {col[i]:g}: values above {HUGE:.3g} in size "
                           f"overflow float64 in the fit's products (squares, g(x)·u) ({int(huge.sum())} such "
                           "row(s) in that column); fix or drop that row, or check the column's units")
        values[c] = col
    if run is not None and run in df.columns:
        labels = df[run].to_numpy()
        unlabeled = pd.isna(df[run]).to_numpy()
        if unlabeled.any():
            raise LogError(f"{where}: row {int(np.nonzero(unlabeled)[0][0])} column {run!r} has no run label")
        starts = np.r_[True, labels[1:] != labels[:-1]]
        run_ids = np.cumsum(starts) - 1
        try:
            count = len(pd.unique(df[run]))
        except TypeError:  # unhashable labels
            raise LogError(f"{where}: column {run!r}: run labels must be numbers or strings") from None
        if count != int(run_ids.max()) + 1:
            first = int(np.nonzero(starts)[0][np.argmax(pd.Series(labels[starts]).duplicated().to_numpy())])
            raise LogError(f"{where}: row {first} column {run!r}: run {labels[first]!r} appears again after another "
                           "run; keep each run's rows together")
    else:
        run_ids = np.zeros(len(df), dtype=np.int64)
    t = values[time]
    step_ok = (np.diff(t) > 0) | (np.diff(run_ids) != 0)
    if not step_ok.all():
        i = int(np.nonzero(~step_ok)[0][0]) + 1
        kind = "repeats" if t[i] == t[i - 1] else "goes back from"
        raise LogError(f"{where}: row {i} column {time!r}: time {t[i]!r} {kind} {t[i - 1]!r} at row {i - 1}; "
                       "time must increase strictly within a run")
    x = np.stack([values[c] for c in state], 1)
    u = np.stack([values[c] for c in control], 1)
    return Log(t, x, u, run_ids.astype(np.int64))


def _check_dtype(column: pd.Series, name: str, where: str) -> None:
    """A `LogError` naming ``name`` and its dtype unless the column holds real numbers (or text/objects, whose
    cells are parsed one by one); booleans are refused, in the column's dtype or as cells, rather than read as 0/1."""
    import pandas as pd

    dtype = column.dtype
    if pd.api.types.is_bool_dtype(dtype) or pd.api.types.is_complex_dtype(dtype) or not (
            pd.api.types.is_numeric_dtype(dtype) or pd.api.types.is_object_dtype(dtype)
            or pd.api.types.is_string_dtype(dtype)):
        raise LogError(f"{where}: column {name!r} has dtype {dtype}, not real numbers: every t, x, u column must "
                       "be numeric (convert it, e.g. a boolean to the input value it stands for)")
    if pd.api.types.is_object_dtype(dtype):
        flags = np.fromiter((isinstance(v, (bool, np.bool_)) for v in column), dtype=bool, count=len(column))
        if flags.any():
            i = int(np.nonzero(flags)[0][0])
            raise LogError(f"{where}: row {i} column {name!r} (dtype {dtype}) is the boolean {column.iloc[i]!r}, "
                           "not a number: every t, x, u must be a finite number")


def check_time_units(log: Log, system: System, where: str = "the log", time: str = "t") -> float | None:
    """The median logged state change per step over the median ``|f(x) + g(x)u|·dt`` of the nominal model (steps
    within a run, ``x, u`` of ``log``: ``(N, n)``, ``(N, m)``), or ``None`` where it is undefined; a
    `LearningWarning` naming the factor where it is off by more than `TIME_UNITS_FACTOR` either way."""
    same = log.run[1:] == log.run[:-1]  # (N-1,): steps that stay in one run
    if not same.any():
        return None
    with torch.no_grad():
        rate = system.dynamics(torch.from_numpy(log.x[:-1][same]), torch.from_numpy(log.t[:-1][same]),
                               torch.from_numpy(log.u[:-1][same])).numpy()
    dt = np.diff(log.t)[same]
    predicted = np.linalg.norm(rate, axis=1) * dt
    moved = np.linalg.norm(np.diff(log.x, axis=0)[same], axis=1)
    ok = np.isfinite(predicted) & np.isfinite(moved)
    if not ok.any():
        return None
    a, b = float(np.median(moved[ok])), float(np.median(predicted[ok]))
    if not (a > 0 and b > 0 and math.isfinite(a / b)):
        return None
    ratio = a / b
    if ratio > TIME_UNITS_FACTOR or ratio < 1 / TIME_UNITS_FACTOR:
        factor = max(ratio, 1 / ratio)
        fix = f"divide it by {factor:.3g}" if ratio < 1 else f"multiply it by {factor:.3g}"
        warnings.warn(
            f"{where}: the time column {time!r} looks off by a factor of about {factor:.3g}: over a logged step "
            f"(median dt {float(np.median(dt)):.3g}) the states change by {a:.3g}, while {system.name}'s nominal "
            f"model moves them by {b:.3g} in that time (medians over {int(ok.sum())} steps); if {time!r} is not in "
            f"the model's time unit (seconds), {fix}", LearningWarning, stacklevel=3)
    return ratio


def run_bounds(run: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The first row and the length of each run, ``(B,)`` each (runs are contiguous, as `read_log` checks)."""
    first = np.flatnonzero(np.r_[True, run[1:] != run[:-1]]) if len(run) else np.zeros(0, dtype=np.int64)
    return first, np.diff(np.r_[first, len(run)])


def _bucket_targets(log: Log, cbf: HOCBF, diff: Any, first: np.ndarray, lengths: np.ndarray,
                    runs: np.ndarray) -> Targets:
    """`differentiate` on the runs ``runs`` (lengths within a factor 2), padded to the longest of them; ``state``
    indexes the whole log's runs."""
    T1 = int(lengths[runs].max())
    offsets = np.arange(T1)
    active = offsets[None, :] < lengths[runs, None]  # (B, T1)
    rows = np.where(active, first[runs, None] + offsets[None, :], 0)
    last = log.t[first[runs] + lengths[runs] - 1]
    t = np.where(active, log.t[rows], last[:, None] + offsets[None, :] - lengths[runs, None] + 1)  # padding: unused
    x = np.where(active[..., None], log.x[rows], 0.0)
    u = np.where(active[..., None], log.u[rows], 0.0)
    B = len(runs)
    h = cbf.barrier.h(torch.from_numpy(x.reshape(B * T1, -1)), torch.from_numpy(t.reshape(-1))).reshape(B, T1)
    targets = differentiate(h.numpy(), t, u[:, :-1], lengths[runs] - 1, cbf.relative_degree, diff)
    targets.state = runs[targets.state]
    return targets


def log_buffer(log: Log, cbfs: Sequence[HOCBF], config: TrainConfig, segments: int = 8,
               windows: list[int] | None = None) -> ReplayBuffer:
    """The measured rows of every barrier; a single run is cut into ``segments`` pseudo-runs for held-out splits.

    Runs are differentiated in groups of lengths within a factor 2 (memory: at most twice the log's rows),
    and the rows kept in log order (by run, then step). ``diff_window = "auto"`` chooses one half-width per
    barrier on the group of the longest runs (the noise level estimated from the log); it is appended to
    ``windows`` when given. The buffer is sized from the log: every row of every barrier is kept, whatever
    ``config.capacity`` (which bounds simulated training's ring, not a log already in memory)."""
    first, lengths = run_bounds(log.run)
    groups = np.ceil(np.log2(np.maximum(lengths, 1))).astype(np.int64)
    rows: list[tuple[Any, ...]] = []
    for i, cbf in enumerate(cbfs):
        diff = config.differentiator()
        parts = []
        for g in np.unique(groups)[::-1]:  # the longest runs first: they choose an "auto" window
            parts.append(_bucket_targets(log, cbf, diff, first, lengths, np.flatnonzero(groups == g)))
            diff = diff.with_window(parts[0].window) if diff.auto else diff
        if windows is not None:
            windows.append(int(parts[0].window))
        order = np.lexsort((np.concatenate([p.step for p in parts]), np.concatenate([p.state for p in parts])))
        targets = Targets(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])[order]
                             for f in dataclasses.fields(Targets) if f.name not in ("window", "noise_std")},
                          window=parts[0].window, noise_std=parts[0].noise_std)
        if len(targets) == 0:
            need = 2 * diff.reach(cbf.relative_degree) + 1
            raise LogError(f"the log's runs are too short to differentiate: at least {need} rows per run are "
                           f"needed for relative degree {cbf.relative_degree}")
        group = targets.state
        if len(first) == 1:  # one recording: contiguous segments stand in for runs
            group = np.minimum(targets.step * segments // max(1, int(lengths[0])), segments - 1)
        where = first[targets.state] + targets.step
        past = None
        if config.history > 0:  # the run's last states and inputs; before its first row: at rest
            past = history_rows(log.x[None], log.u[None], np.zeros_like(where), where, config.history,
                                first[targets.state])
        rows.append((log.x[where], log.t[where], targets.u, targets.derivs, targets.h, i, group, targets.u_lower,
                     past))
    buffer = ReplayBuffer(sum(len(r[0]) for r in rows), config.seed)
    for r in rows:
        buffer.add(*r)
    return buffer


def _as_cbfs(system: System, barriers: Any, K: Sequence[float] | None) -> list[HOCBF]:
    items = barriers if isinstance(barriers, (list, tuple)) else [barriers]
    out = []
    for item in items:
        if isinstance(item, HOCBF):
            out.append(item)
        elif isinstance(item, Barrier):
            if K is None:
                raise ConfigError(f"fit_log: pass K (ECBF gains) for barrier {item!r}, or an HOCBF chain")
            out.append(HOCBF.exponential(item, system, K))
        else:
            raise ConfigError(f"fit_log: barriers must be Barrier or HOCBF objects, got {type(item).__name__}")
    if not out:
        raise ConfigError("fit_log needs at least one barrier")
    return out


def checkpoint_path(out: str | os.PathLike | None) -> Path:
    """Where `fit_log` writes: ``out`` (default ``residuals.pt``; a folder, or a path ending in ``/``: the file
    ``residuals.pt`` in it), checked writable now, before any training."""
    if out is not None and not str(out).strip():
        raise ConfigError("fit_log: out (--out) is empty: give the checkpoint's path, e.g. residuals.pt")
    text = str(out) if out is not None else "residuals.pt"
    return writable_file(text, "residuals.pt", "fit_log: out (--out)")


def fit_log(log: str | os.PathLike | pd.DataFrame, system: System | SafetyFilter,
            barriers: Barrier | HOCBF | Sequence[Barrier | HOCBF] | TrainConfig | None = None,
            K: Sequence[float] | None = None, config: TrainConfig | None = None,
            out: str | os.PathLike | None = None, *, time: str = "t", state: Sequence[str] | None = None,
            control: Sequence[str] | None = None, run: str | None = "run", epochs: int | None = None) -> Path:
    """Train one residual per barrier on a robot log, write a checkpoint (default ``residuals.pt``), return its path.

    ``system`` is the nominal model and ``barriers`` HOCBFs on it, or barriers with the ECBF gains
    ``K``; or ``system`` is a nominal `SafetyFilter` (its system and HOCBFs), as in
    ``fit_log(log, filter, config)``. ``epochs`` passes over the log (default
    ``config.epochs × config.rounds``, the passes simulated training makes in all). The
    checkpoint's ``extra`` holds the held-out RMSE, the margins and the config
    (`hocbf.learning.checkpoint.read_checkpoint`).
    """
    if isinstance(barriers, TrainConfig):  # fit_log(log, filter, config)
        if config is not None:
            raise ConfigError("fit_log got two configs (barriers= and config=)")
        barriers, config = None, barriers
    if isinstance(system, SafetyFilter):
        if barriers is not None:
            raise ConfigError("fit_log: pass either a SafetyFilter or a system with barriers, not both")
        system, barriers = system.system, system.cbfs
    if barriers is None:
        raise ConfigError("fit_log needs the barriers (HOCBFs, or barriers with K) or a SafetyFilter")
    config = config or TrainConfig()
    out = checkpoint_path(out)
    cbfs = _as_cbfs(system, barriers, K)
    for cbf in cbfs:
        if cbf.system is not system and (cbf.system.name != system.name or cbf.system.params != system.params):
            raise ConfigError(f"fit_log: {cbf} is built on {cbf.system!r}, not the given system {system!r}")
    parsed = read_log(log, system, time=time, state=state, control=control, run=run)
    check_time_units(parsed, system, str(log) if not hasattr(log, "columns") else "the log", time)
    passes = epochs if epochs is not None else config.epochs * config.rounds
    with training_context(config.num_threads, quiet=not config.progress):
        windows: list[int] = []
        buffer = log_buffer(parsed, cbfs, config, windows=windows)
        ids = buffer.trajectory_ids()
        if len(ids) < 2:
            raise LogError("the log is too short to hold out data for the RMSE and the margin")
        k = min(len(ids) - 1, max(1, math.ceil(config.calib_fraction * len(ids))))
        calib = np.sort(np.random.default_rng(config.seed).permutation(ids)[:k])
        train_ids = np.setdiff1d(ids, calib)
        fitted = TrainConfig(**{**config.model_dump(), "epochs": passes})  # checked: epochs may be the caller's
        models = []
        for i, cbf in enumerate(cbfs):
            model = new_residual(cbf, config, config.seed + 1000 * (i + 1))
            rows = buffer.rows(i, train_ids)
            fit_residual(model, cbf, rows, fitted, seed=config.seed)
            set_trust_level(model, rows)
            models.append(model)
        rmse, margins = finish(cbfs, models, buffer, calib, config)
        checks = [model_checks(cbf, m, buffer.rows(i, calib)) for i, (cbf, m) in enumerate(zip(cbfs, models))]
    warn(f"fit_log of {Path(str(log)).name if not hasattr(log, 'columns') else 'a table'}",
         [f for cbf, c in zip(cbfs, checks) for f in model_findings(c, cbf.barrier.name)])
    extra = {"source": "fit_log", "rows": len(buffer), "rmse": rmse, "margins": margins,
             "config": config.model_dump(mode="json"), "diff_windows": windows, "trust": checks,
             "epochs": passes}
    return save_residuals(out, models, extra)
