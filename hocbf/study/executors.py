"""Where a study's cells run: `LocalExecutor` (processes on this machine) or `RayExecutor` (a Ray cluster).

An executor takes the cells still to do and yields each cell's outcome as it finishes; the runner writes
the results after each one, so where a cell ran never shows in ``OUT`` and ``--resume`` works across
executors. `make_executor` builds one from an `ExecutorSpec` (the ``[executor]`` table, `with_flags` over it).
"""
from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing
import os
import shutil
import signal
import socket
import sys
import tempfile
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Generator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, TypeVar

import torch

from ..errors import ConfigError, HocbfError
from .config import Cell, ExecutorSpec, StudyConfig

R = TypeVar("R")
#: what an executor runs per cell: ``task(config, cell, progress) → outcome`` (`hocbf.study.runner.run_cell`)
CellTask = Callable[[StudyConfig, Cell, bool], R]

RAY_MISSING = "--executor ray needs Ray, which is not installed: pip install hocbf[ray]"


class WorkerDied(HocbfError, RuntimeError):
    """A local worker process ended without returning its cell (a signal, the out-of-memory killer)."""


#: how often a waiting driver looks at its stop event (seconds)
POLL = 0.2


class Executor(ABC):
    """Runs cells somewhere and yields their outcomes as they finish."""

    @abstractmethod
    def run(self, task: CellTask[R], config: StudyConfig, cells: Sequence[Cell], progress: bool = False,
            stop: threading.Event | None = None) -> Generator[R, None, None]:
        """``task(config, cell, ·)`` for every cell of ``cells``; yield each result as it is done (any order).
        Once ``stop`` is set, start no more cells, yield those that finish, then return."""


class LocalExecutor(Executor):
    """``workers`` spawned processes on this machine (in this process when 1), one cell at a time each."""

    def __init__(self, workers: int = 1) -> None:
        ExecutorSpec("local", workers=workers)  # validates
        self.workers = workers

    def __repr__(self) -> str:
        return f"LocalExecutor(workers={self.workers})"

    def run(self, task: CellTask[R], config: StudyConfig, cells: Sequence[Cell], progress: bool = False,
            stop: threading.Event | None = None) -> Generator[R, None, None]:
        """In order in this process (``workers == 1``), else in a spawn pool, finished ones by cell index.
        The workers die with this process (`worker_init`); an error or a second interrupt kills them."""
        stop = stop or threading.Event()
        if self.workers == 1 or len(cells) <= 1:
            for cell in cells:
                if stop.is_set():
                    return
                yield task(config, cell, progress)
            return
        ctx = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(max_workers=min(self.workers, len(cells)), mp_context=ctx,
                                   initializer=worker_init, initargs=(os.getpid(),))
        running = Path(tempfile.mkdtemp(prefix="hocbf-cells-"))  # worker pid -> the cell it runs (`_tracked`)
        try:
            index = {pool.submit(_tracked, task, running, config, cell, False): cell.index for cell in cells}
            cells_by = {cell.index: cell for cell in cells}
            pending = set(index)
            while pending:
                if stop.is_set():  # the running cells finish; the queued ones never start
                    pending = {f for f in pending if not f.cancel()}
                finished, pending = wait(pending, timeout=POLL, return_when=FIRST_COMPLETED)
                for future in sorted(finished, key=index.__getitem__):
                    if future.cancelled():
                        continue
                    if isinstance(future.exception(), BrokenProcessPool):
                        dead = dead_cells(running) or [index[future]]
                        names = " or ".join(repr(cells_by[i].name) for i in dead if i in cells_by)
                        raise WorkerDied(f"a worker process died (killed, or out of memory) while running cell "
                                         f"{names}; the cells finished before are kept: --resume runs the rest"
                                         ) from None
                    yield future.result()
        except BaseException:
            kill_workers(pool)
            raise
        finally:
            shutil.rmtree(running, ignore_errors=True)
        pool.shutdown(wait=True)


def _tracked(task: CellTask[R], running: Path, config: StudyConfig, cell: Cell, progress: bool) -> R:
    """``task(config, cell, progress)`` in a worker, with ``running/<pid>`` naming the cell while it runs (so that
    a worker that dies is blamed on its own cell, not on the first one the broken pool failed)."""
    mark = running / str(os.getpid())
    mark.write_text(str(cell.index))
    try:
        return task(config, cell, progress)
    finally:
        mark.unlink(missing_ok=True)


def dead_cells(running: Path) -> list[int]:
    """The indices of the cells whose worker process is gone (its mark left behind, the process dead)."""
    dead = []
    for mark in sorted(running.iterdir()) if running.is_dir() else []:
        try:
            pid, cell = int(mark.name), int(mark.read_text())
        except (OSError, ValueError):
            continue
        if not _alive(pid):
            dead.append(cell)
    return sorted(dead)  # in the study's order, whichever worker's process id is lower


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    if Path("/proc/self/stat").exists():  # Linux: the state letter after the command name
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
        except (OSError, IndexError):
            return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


class RayExecutor(Executor):
    """One Ray task per cell on the cluster at ``address`` (``HOST:PORT``, ``ray://HOST:10001``; ``None`` or
    ``"auto"``: ``RAY_ADDRESS`` or the cluster started on this machine; ``"local"``: a new Ray here, for this run),
    each task holding ``cpus_per_task`` CPUs and ``gpus_per_task`` GPUs (fractions share one). A connection this
    process already holds (`ray.init` called before) is used as it is, and left open."""

    def __init__(self, address: str | None = None, cpus_per_task: float = 1.0, gpus_per_task: float = 0.0) -> None:
        try:
            import ray  # noqa: F401  (the optional extra)
        except ImportError:
            raise ConfigError(RAY_MISSING) from None
        ExecutorSpec("ray", address=address, cpus_per_task=cpus_per_task, gpus_per_task=gpus_per_task)  # validates
        self.address, self.cpus_per_task, self.gpus_per_task = address, float(cpus_per_task), float(gpus_per_task)

    def __repr__(self) -> str:
        return (f"RayExecutor(address={self.address!r}, cpus_per_task={self.cpus_per_task:g}, "
                f"gpus_per_task={self.gpus_per_task:g})")

    def run(self, task: CellTask[R], config: StudyConfig, cells: Sequence[Cell], progress: bool = False,
            stop: threading.Event | None = None) -> Generator[R, None, None]:
        """Submit every cell at once; yield results as `ray.wait` returns them; cancel the rest on any error
        (``stop`` set: once the cells already running finish, or at once, as Ray cannot tell them apart)."""
        import ray

        if not cells:
            return
        owned = self._connect(ray)
        try:
            remote, config_ref = ray.remote(_ray_cell), ray.put(config)
            pending = [remote.options(num_cpus=self.cpus_per_task, num_gpus=self.gpus_per_task,
                                      name=f"hocbf {config.name} {cell.name}").remote(task, config_ref, cell)
                       for cell in cells]
            try:
                while pending and not (stop is not None and stop.is_set()):
                    ready, pending = ray.wait(pending, num_returns=1, timeout=POLL)
                    if ready:
                        yield ray.get(ready[0])
                for ref in pending:
                    ray.cancel(ref, force=True)
            except BaseException:
                for ref in pending:
                    ray.cancel(ref, force=True)
                raise
        finally:
            if owned:
                ray.shutdown()

    def _connect(self, ray: Any) -> bool:
        """Connect this process to the cluster unless it is already; whether it connected now."""
        if ray.is_initialized():
            return False
        _check_reachable(self.address)
        try:
            ray.init(address=self.address or "auto", include_dashboard=False, logging_level="WARNING",
                     configure_logging=True)
        except ConnectionError as exc:
            where = f"at {self.address}" if self.address else "on this machine (nor RAY_ADDRESS)"
            raise ConfigError(f"--executor ray: no Ray cluster {where}: start one with `ray start --head` and pass "
                              f"--address HEAD:6379 ({exc})") from None
        return True


def _check_reachable(address: str | None, timeout: float = 5.0) -> None:
    """Refuse a ``HOST:PORT`` address that takes no TCP connection (`ray.init` would wait on it for minutes)."""
    if address is None or address in ("auto", "local") or "://" in address:
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"--address {address!r}: expected HOST:PORT (the head's GCS port, 6379 by default), "
                          "ray://HOST:10001, auto or local")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise ConfigError(f"--address {address}: no Ray head answers there ({exc}); start one with "
                          f"`ray start --head --port={port}` or fix the address") from None


def _ray_cell(task: CellTask[R], config: StudyConfig, cell: Cell) -> R:
    """A cell inside a Ray worker: one torch thread (as in a local worker), no progress bar."""
    _one_thread()
    return task(config, cell, False)


def _one_thread() -> None:
    torch.set_num_threads(1)


#: prctl(2) option: the signal this process gets when its parent dies (Linux)
PR_SET_PDEATHSIG = 1


_WORKER = [False]


def in_worker() -> bool:
    """Whether this process is a local worker (`worker_init` ran: SIGINT is ignored here)."""
    return _WORKER[0]


def worker_init(parent: int) -> None:
    """A local worker: one torch thread; SIGKILL when the driver ``parent`` dies (Linux); deaf to SIGINT and
    SIGTERM (sent to the whole process group by a terminal or `timeout`: the driver decides what they stop)."""
    _WORKER[0] = True
    _one_thread()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # the driver died before prctl took hold
        os._exit(1)


def kill_workers(pool: ProcessPoolExecutor) -> None:
    """Stop ``pool`` now: cancel what is queued and SIGKILL every worker (a running cell is lost)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())  # no public handle on the workers
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.kill()
    for process in processes:
        process.join(timeout=5)


def make_executor(spec: ExecutorSpec) -> Executor:
    """The executor ``spec`` describes (``spec.kind``: ``"local"`` or ``"ray"``)."""
    if spec.kind == "ray":
        return RayExecutor(spec.address, spec.cpus_per_task, spec.gpus_per_task)
    return LocalExecutor(spec.workers)


#: the command-line flag of each `ExecutorSpec` field, and the executor kind it belongs to
FLAGS = {"workers": ("--workers", "local"), "address": ("--address", "ray"),
         "cpus_per_task": ("--ray-cpus-per-task", "ray"), "gpus_per_task": ("--ray-gpus-per-task", "ray")}


def with_flags(spec: ExecutorSpec, kind: str | None = None, **flags: Any) -> ExecutorSpec:
    """``spec`` (the study's ``[executor]``) with the command line's ``--executor kind`` and flags (``None``: not
    given) over it; a flag of the other kind is an error naming it."""
    kind = kind or spec.kind
    given = {k: v for k, v in flags.items() if v is not None}
    for key in given:
        if key not in FLAGS:
            raise ConfigError(f"unknown executor setting {key!r}; the settings are {', '.join(FLAGS)}")
        flag, belongs = FLAGS[key]
        if belongs != kind:
            raise ConfigError(f"{flag} is for --executor {belongs}, but this run uses --executor {kind}: drop "
                              f"{flag} or add --executor {belongs}")
    return dataclasses.replace(spec, kind=kind, **given)
