"""`writable_file`: where a command will write its one output file, checked before any work is done; `umask`."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .errors import ConfigError


def writable_file(out: str, default: str, what: str, suffix: str = "") -> Path:
    """``out`` as a file (a folder, or a path ending in ``/``: ``default`` in it; ``suffix`` appended where it lacks
    it), checked writable now by a probe file in its nearest existing folder (the missing ones are made when it is
    written); else a `ConfigError` that starts with ``what`` (the argument, e.g. ``--out``)."""
    path = Path(out)
    if out.endswith(("/", os.sep)) or path.is_dir():
        path = path / default
    if suffix and path.suffix != suffix:
        path = path.with_name(path.name + suffix)
    if path.is_dir():
        raise ConfigError(f"{what} {path} is a folder; give a file name" + (f" ending in {suffix}" if suffix else ""))
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        if not folder.is_dir():
            raise NotADirectoryError(f"{folder} is a file")
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"{what} {path} cannot be written ({exc.strerror or exc}); pick another path") from None
    return path


def umask() -> int:
    """The process's umask (read by setting it and setting it back): files written through a temporary file get
    ``0o666 & ~umask()``, the mode ``open()`` would give them (mkstemp makes 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask
