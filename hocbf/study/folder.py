"""Who may write an output folder: one run at a time (an OS lock), and only into files a study declared.

A run's manifest (``OUT/study.json``) lists every file that run may write (``files``, `declared`); `hocbf plot`
adds its figures there. A fresh run deletes exactly the files the previous manifest lists, and refuses a folder
that holds another study's results or files no manifest lists, unless ``overwrite``.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from . import results

#: the lock file of a running study (left in place: removing a locked file would let a third run in)
LOCK = ".hocbf.lock"
#: what `results.atomic_write` and `results.prepare_folder` leave behind when killed mid-write
_SCRATCH = re.compile(r"^\.(?P<name>.+)\.[^.]+\.tmp$|^\.write-test\.")
#: a study name: it becomes the folder ``runs/<name>``
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


def check_name(name: str, source: str) -> None:
    """Refuse a study name that is not one plain folder name (``"../../x"``, ``"a/b"``, ``""``)."""
    if not NAME.match(name) or ".." in name:
        raise ConfigError(f"{source}: study.name: {name!r} must be a plain folder name (letters, digits, "
                          "'_', '.', '+', '-'; no '/', no '..'): it names the default output folder runs/<name>")


def inside(root: Path, path: Path) -> Path:
    """``path``, which must resolve inside ``root``."""
    if not path.resolve().is_relative_to(root.resolve()):
        raise ConfigError(f"output folder {path} is outside {root}; pick another study.name or give --out")
    return path


@contextlib.contextmanager
def locked(out: Path) -> Iterator[None]:
    """Hold an exclusive `fcntl.flock` on ``OUT/.hocbf.lock`` (the kernel drops it when this process dies)."""
    path = Path(out) / LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise ConfigError(f"{out} is in use by another hocbf run (pid {holder}); wait for it to finish, "
                              "or pick another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def declared(manifest: dict[str, Any] | None) -> set[str]:
    """The files (relative POSIX paths) the run behind ``manifest`` may have written; a manifest from before
    ``files`` existed: the fixed names, every ``trajectories/cell-NNN.npz`` and ``figures/``."""
    if manifest is None:
        return set()
    fixed = {results.MANIFEST, results.CSV, results.PARQUET}
    files = manifest.get("files")
    if isinstance(files, list):
        return fixed | {f for f in files if isinstance(f, str)} | {f for f in manifest.get("figures", [])
                                                                   if isinstance(f, str)}
    return fixed | {"trajectories/*", "figures/*"}


def _ours(rel: str, mine: set[str]) -> bool:
    if rel == LOCK or rel in mine:
        return True
    head, _, name = rel.rpartition("/")
    folder = f"{head}/" if head else ""
    scratch = _SCRATCH.match(name)
    if scratch and (scratch.group("name") is None or f"{folder}{scratch.group('name')}" in mine):
        return True
    return f"{folder}*" in mine and head in (results.TRAJECTORIES, "figures")


def foreign(out: Path, manifest: dict[str, Any] | None, limit: int = 5) -> list[str]:
    """Up to ``limit`` files under ``out`` that neither ``manifest`` nor hocbf's scratch names account for."""
    mine, found = declared(manifest), []
    for root, dirs, files in os.walk(out):
        dirs.sort()
        for name in sorted(files):
            rel = Path(root, name).relative_to(out).as_posix()
            if not _ours(rel, mine):
                found.append(rel)
                if len(found) >= limit:
                    return found
    return found


def claim(out: Path, name: str, resume: bool, overwrite: bool) -> dict[str, Any] | None:
    """Check that a run of study ``name`` may write ``out``; the manifest there (``None``: none, or ignored
    under ``overwrite``)."""
    try:
        manifest = results.read_manifest(out)
    except ConfigError:
        if not overwrite:
            raise
        manifest = None
    if overwrite:
        return manifest
    if manifest is not None and manifest.get("study") != name:
        raise ConfigError(f"{out} holds the results of study {manifest.get('study')!r} (from "
                          f"{manifest.get('source')}), not {name!r}: pick another --out, or add --overwrite to "
                          "replace them")
    if not (resume and manifest is not None):
        strays = foreign(out, manifest)
        if strays:
            raise ConfigError(f"{out} holds files that no hocbf run of study {name!r} wrote ({', '.join(strays)}"
                              f"{', ...' if len(strays) >= 5 else ''}): pick an empty or new --out, or add "
                              "--overwrite to write there anyway (those files are kept)")
    return manifest


def clean(out: Path, manifest: dict[str, Any] | None) -> None:
    """Delete the files the run behind ``manifest`` wrote (results, trajectories, figures), and their scratch."""
    mine = declared(manifest) | {results.CSV, results.PARQUET}
    for root, _, files in os.walk(out):
        for name in files:
            path = Path(root, name)
            rel = path.relative_to(out).as_posix()
            if rel not in (LOCK, results.MANIFEST) and _ours(rel, mine):
                path.unlink(missing_ok=True)
