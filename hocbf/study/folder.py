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
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from . import results

#: the lock file of a running study (left in place after a run; a run that holds it checks that the name still
#: points at the file it locked, so that a refused run may remove the lock it created)
LOCK = ".hocbf.lock"
#: what `results.atomic_write` and `results.prepare_folder` leave behind when killed mid-write
_SCRATCH = re.compile(r"^\.(?P<name>.+)\.[^.]+\.tmp$|^\.write-test\.[A-Za-z0-9_]{8}$")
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
    """Hold an exclusive `fcntl.flock` on ``OUT/.hocbf.lock`` (the kernel drops it when this process dies).

    The lock is never followed (``O_NOFOLLOW``: a symbolic link there is refused, its target untouched), must be
    a plain file of one link, is created with the umask's mode, and is removed again when this run created it
    and was refused (a `ConfigError` inside)."""
    path = Path(out) / LOCK
    fd, created = _open_lock(path, out)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise ConfigError(f"{out} is in use by another hocbf run (pid {holder}); wait for it to finish, "
                              "or pick another --out") from None
        if not _same_file(fd, path):  # removed by a refused run between our open and our lock
            raise ConfigError(f"{out} is in use by another hocbf run (its lock was replaced); try again, or "
                              "pick another --out")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield
        except ConfigError:
            if created and _same_file(fd, path):  # refused: leave the folder as it was (we still hold the lock)
                path.unlink(missing_ok=True)
            raise
    finally:
        os.close(fd)  # releases the lock


def _open_lock(path: Path, out: Path) -> tuple[int, bool]:
    """The lock's descriptor, and whether this call created the file; never through a link."""
    flags = os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC
    try:
        try:
            fd, created = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o666), True  # the umask applies
        except FileExistsError:
            fd, created = os.open(path, flags), False
    except OSError as exc:
        if path.is_symlink():
            raise ConfigError(f"{path} is a symbolic link (to {os.readlink(path)!r}), not hocbf's lock: hocbf "
                              "never writes through it; remove it, or pick another --out") from None
        raise ConfigError(f"cannot open the lock {path} ({exc.strerror or exc}); pick another --out") from None
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode) or info.st_nlink != 1:
        os.close(fd)
        what = "not a plain file" if not stat.S_ISREG(info.st_mode) else f"a file with {info.st_nlink} hard links"
        raise ConfigError(f"{path} is {what}, not hocbf's lock: hocbf writes no file another name shares; "
                          f"remove it, or pick another --out")
    return fd, created


def _same_file(fd: int, path: Path) -> bool:
    """Whether ``path`` (not followed) is still the file open as ``fd``."""
    try:
        now = os.stat(path, follow_symlinks=False)
    except FileNotFoundError:
        return False
    held = os.fstat(fd)
    return (now.st_dev, now.st_ino) == (held.st_dev, held.st_ino)


def declared(manifest: dict[str, Any] | None) -> set[str]:
    """The files (relative POSIX paths) the run behind ``manifest`` may have written: the fixed names and what its
    ``files`` and ``figures`` list. A file a manifest does not list was not written by that run (a manifest from
    before ``files`` existed declares no trajectory and no figure it does not name)."""
    if manifest is None:
        return set()
    fixed = {results.MANIFEST, results.CSV, results.PARQUET}
    listed = [*_strings(manifest.get("files")), *_strings(manifest.get("figures"))]
    return fixed | {f for f in listed if _plain(f)}


def _strings(value: Any) -> list[str]:
    return [v for v in value if isinstance(v, str)] if isinstance(value, list) else []


def _plain(rel: str) -> bool:
    """Whether ``rel`` names one file under the folder (no glob, no ``..``, not absolute)."""
    parts = rel.split("/")
    return bool(rel) and not rel.startswith("/") and all(p not in ("", ".", "..") for p in parts) \
        and not any(c in rel for c in "*?[")


def _ours(rel: str, mine: set[str]) -> bool:
    if rel == LOCK or rel in mine:
        return True
    head, _, name = rel.rpartition("/")
    folder = f"{head}/" if head else ""
    scratch = _SCRATCH.match(name)
    return bool(scratch) and (scratch.group("name") is None or f"{folder}{scratch.group('name')}" in mine)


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
