"""The output folder of a study run: results table (CSV + Parquet), manifest, trajectories, all written atomically.

    OUT/study.json                 what ran: study name, source, fingerprint, the (quick-merged) TOML, the code and
                                   library versions (``provenance``), and what the run cost (``cost``: wall and
                                   CPU time, peak memory, load average)
    OUT/results.csv, .parquet      one row per (cell, method), rewritten after each cell
    OUT/trajectories/cell-NNN.npz  the rollouts of cell NNN per method (for `hocbf plot`)
    OUT/figures/                   written by `hocbf plot` (listed in the manifest's ``figures``)
    OUT/.hocbf.lock                the lock of the run writing there (`hocbf.study.folder`)
"""
from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import resource
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .. import __version__
from ..errors import ConfigError, DiskFullError
from ..output_path import umask
from . import provenance
from .config import StudyConfig

#: columns that measure time: they differ between runs, everything else is bit-for-bit reproducible
TIMING_COLUMNS = ("train_seconds", "eval_seconds")
#: what the printed table shows (the files hold every column)
SHOWN_COLUMNS = ("cell", "method", "trajectories", "unsafe", "safe_rate", "safe_rate_tol", "goal_rate", "min_h",
                 "median_min_h", "qp_infeasible", "residual_rmse", "trust", "train_seconds", "eval_seconds")

MANIFEST, CSV, PARQUET, TRAJECTORIES = "study.json", "results.csv", "results.parquet", "trajectories"


def atomic_write(path: Path, write: Callable[[Any], None], binary: bool = True) -> None:
    """Write ``path`` through ``write(file)`` into a temporary file beside it, then `os.replace`; a full disk is
    a `DiskFullError` naming ``path`` and the space left (the previous ``path``, if any, is kept)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise disk_full(path, exc) or exc
    try:
        with os.fdopen(fd, "wb" if binary else "w") as fh:
            write(fh)
        os.chmod(tmp, 0o666 & ~umask())  # mkstemp makes 0600: give the file the mode open() would
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        full = disk_full(path, exc) if isinstance(exc, OSError) else None
        if full is not None:
            raise full from exc
        raise


def disk_full(path: Path, exc: BaseException) -> DiskFullError | None:
    """A `DiskFullError` naming ``path`` and the space left where ``exc`` is ``ENOSPC``/``EDQUOT``, else ``None``."""
    if not isinstance(exc, OSError) or isinstance(exc, DiskFullError) or exc.errno not in (errno.ENOSPC,
                                                                                             errno.EDQUOT):
        return None
    folder = Path(path).parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        free = f"{shutil.disk_usage(folder).free / 2**20:.1f} MiB free on {folder}"
    except OSError:
        free = f"the free space on {folder} unknown"
    error = DiskFullError(f"no space left to write {path} ({free}): what was written before is kept; free some "
                          "space and run the command again (hocbf run --resume keeps the finished cells)")
    error.errno, error.path = exc.errno, Path(path)  # (not .filename: OSError would print that instead)
    return error


def prepare_folder(out: Path) -> None:
    """Create ``out`` if need be and check that files can be written there (before any cell runs)."""
    try:
        Path(out).mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test.", dir=out)
        os.close(fd)
        with contextlib.suppress(FileNotFoundError):  # a run holding the folder may clean our probe first
            os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"output folder {out} is not a writable folder ({exc.strerror or exc}); "
                          "pick another --out") from None


def write_results(table: pd.DataFrame, out: Path) -> None:
    """``OUT/results.csv`` and ``OUT/results.parquet``, each replaced atomically."""
    atomic_write(out / CSV, lambda fh: table.to_csv(fh, index=False), binary=False)
    atomic_write(out / PARQUET, lambda fh: table.to_parquet(fh, index=False))


def read_results(out: Path) -> pd.DataFrame | None:
    """The results table of ``out`` (``None`` if there is none yet)."""
    path = Path(out) / PARQUET
    if not path.exists():
        return None
    try:
        return pd.read_parquet(path)
    except Exception as exc:  # written atomically by us: damaged from outside
        raise ConfigError(f"{path} is not a readable results table ({type(exc).__name__}: {exc}); delete it to "
                          "run every cell again, or pick another --out") from exc


def study_files(config: StudyConfig) -> list[str]:
    """Every file a run of ``config`` may write in ``OUT`` (relative POSIX paths), declared before it is written."""
    cells = [trajectory_path(Path(), cell.index).as_posix() for cell in config.cells]
    return [MANIFEST, CSV, PARQUET, *cells]


def write_manifest(out: Path, config: StudyConfig, figures: Sequence[str] = ()) -> None:
    """``OUT/study.json``: what produced the results, and the files it writes (``figures``: from `hocbf plot`).

    ``provenance``: the code and the library versions of this run (`hocbf.study.provenance`); a resumed run whose
    earlier cells came from other code or versions keeps theirs in ``provenance_earlier``. ``inputs``: the hashes
    of the imported modules and the files the tables name (`provenance.run_inputs`), which ``--resume`` checks."""
    now = provenance.provenance()
    # a resumed run keeps the results table (a fresh one has deleted it, and its earlier manifest is stale)
    resumed = (Path(out) / PARQUET).exists() and (Path(out) / MANIFEST).exists()
    old = read_manifest(out) if resumed else None
    earlier = [] if old is None else [p for p in [*old.get("provenance_earlier", []), old.get("provenance")]
                                      if isinstance(p, dict) and p != now]
    data = {"study": config.name, "source": config.source, "fingerprint": config.fingerprint,
            "quick": config.quick, "hocbf": now["hocbf"] or __version__, "config": config.raw,
            "files": study_files(config), "figures": sorted(figures), "provenance": now,
            "inputs": provenance.run_inputs(config), **({"provenance_earlier": earlier} if earlier else {})}
    _dump_manifest(out, data)


def _dump_manifest(out: Path, data: Mapping[str, Any]) -> None:
    atomic_write(out / MANIFEST, lambda fh: json.dump(data, fh, indent=1, sort_keys=True, default=str), binary=False)


def record_figures(out: Path, paths: Sequence[Path]) -> None:
    """Add the figure files ``paths`` (under ``out``) to the manifest, so that a fresh run deletes them."""
    manifest = read_manifest(out) or {}
    rel = {Path(p).resolve().relative_to(Path(out).resolve()).as_posix() for p in paths}
    old = manifest.get("figures")
    _dump_manifest(out, {**manifest, "figures": sorted(rel | set(old if isinstance(old, list) else []))})


class RunCost:
    """The cost of one `hocbf run`, started at construction: `record` adds it to the manifest's ``cost``."""

    def __init__(self) -> None:
        self.wall, self.cpu, self.load = time.perf_counter(), _cpu_seconds(), os.getloadavg()

    def record(self, out: Path, cells: int, resumed: bool) -> None:
        """``cost``: wall and CPU seconds (this process and its finished worker processes; not a remote
        executor's), peak RSS (MiB, of the largest such process), the 1/5/15-min load average at start and
        end, the cells run (``resumed``: others were kept)."""
        usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
        cost = {"wall_s": time.perf_counter() - self.wall, "cpu_s": _cpu_seconds() - self.cpu,
                "peak_rss_mib": max(u.ru_maxrss for u in usage) / 1024, "load_start": list(self.load),
                "load_end": list(os.getloadavg()), "cpus": os.cpu_count(), "cells": cells, "resumed": resumed}
        _dump_manifest(out, {**(read_manifest(out) or {}), "cost": cost})


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its children that have finished."""
    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def read_manifest(out: Path) -> dict[str, Any] | None:
    """``OUT/study.json`` as a dict (``None`` if absent)."""
    path = Path(out) / MANIFEST
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path} is not valid JSON ({exc}); it is written by `hocbf run`") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path} is not a hocbf manifest (a JSON object); it is written by `hocbf run`")
    return data


def trajectory_path(out: Path, cell_index: int) -> Path:
    return Path(out) / TRAJECTORIES / f"cell-{cell_index:03d}.npz"


def save_trajectories(out: Path, cell_index: int, data: Mapping[str, Mapping[str, np.ndarray]]) -> None:
    """``data[method][key]`` arrays of one cell into ``OUT/trajectories/cell-NNN.npz`` (atomic)."""
    flat = {f"{method}/{key}": value for method, arrays in data.items() for key, value in arrays.items()}
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **flat)
    atomic_write(trajectory_path(out, cell_index), lambda fh: fh.write(buffer.getvalue()))


def load_trajectories(out: Path, cell_index: int) -> dict[str, dict[str, np.ndarray]]:
    """The arrays `save_trajectories` wrote, by method (empty if the file is missing)."""
    path = trajectory_path(out, cell_index)
    if not path.exists():
        return {}
    result: dict[str, dict[str, np.ndarray]] = {}
    with np.load(path) as npz:
        for name in npz.files:
            method, key = name.split("/", 1)
            result.setdefault(method, {})[key] = npz[name]
    return result


def reproducible(table: pd.DataFrame) -> pd.DataFrame:
    """The table without its timing columns (what two runs of the same study share bit for bit)."""
    return table.drop(columns=[c for c in TIMING_COLUMNS if c in table.columns])


def format_table(table: pd.DataFrame) -> str:
    """The results table as text (the main columns; rates as percentages, as the figures print them;
    ``-`` where a value does not apply, e.g. ``goal_rate`` of a study without ``[goal]`` or every measure of
    ``oracle`` on a plant without a model; the ``note`` column where a row has one, as in the docs)."""
    from .style import percent

    cols = [c for c in SHOWN_COLUMNS if c in table.columns]
    if "note" in table.columns and table["note"].fillna("").astype(str).str.strip().any():
        cols.append("note")
    shown = table[cols].copy().astype(object)
    formats = {**dict.fromkeys(("safe_rate", "safe_rate_tol", "goal_rate"), lambda v: percent(float(v))),
               **dict.fromkeys(("train_seconds", "eval_seconds"), lambda v: f"{v:.1f}"),
               **dict.fromkeys(("min_h", "median_min_h", "residual_rmse"), lambda v: f"{v:.4g}")}
    for col in cols:
        fmt = formats.get(col, lambda v: v)
        shown[col] = shown[col].map(lambda v, fmt=fmt: "-" if _missing(v) else fmt(v))
    return shown.to_string(index=False)


def _missing(value: Any) -> bool:
    """Whether a table cell holds no value (NaN, ``pd.NA``, ``None``; a blank ``trust`` or ``note`` too)."""
    if isinstance(value, str):
        return not value.strip()
    try:
        return bool(pd.isna(value))
    except (TypeError, ValueError):
        return False
