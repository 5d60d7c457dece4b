"""Compile generated C once per source text, cached on disk, and load it with ctypes.

The cache key is the SHA-256 of the source and the compiler command, so a changed parameter
(which changes the constants in the source) can never load a stale library.
Set ``HOCBF_CACHE_DIR`` to move the cache, ``HOCBF_CC`` (or ``CC``) to pick the compiler.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

#: exact IEEE arithmetic (no fused multiply-add, no fast-math), so results match torch to rounding
FLAGS = ("-O2", "-shared", "-fPIC", "-ffp-contract=off", "-fno-math-errno", "-std=gnu11")


class BuildError(RuntimeError):
    """No C compiler, or the generated C did not compile."""


@lru_cache(maxsize=1)
def compiler() -> str | None:
    """The C compiler found (``HOCBF_CC``, ``CC``, ``gcc``, ``cc``), or ``None``."""
    for name in (os.environ.get("HOCBF_CC"), os.environ.get("CC"), "gcc", "cc", "clang"):
        if name:
            path = shutil.which(name)
            if path:
                return path
    return None


def cache_dir() -> Path:
    """Where compiled kernels are kept."""
    root = os.environ.get("HOCBF_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "hocbf", "kernels")
    return Path(root)


_loaded: dict[str, ctypes.CDLL] = {}


def build(source: str) -> ctypes.CDLL:
    """The shared library of ``source``, compiled on first use and then loaded from the cache."""
    cc = compiler()
    if cc is None:
        raise BuildError("no C compiler found (set HOCBF_CC or CC, or install gcc)")
    key = hashlib.sha256("\0".join([source, cc, *FLAGS]).encode()).hexdigest()[:32]
    if key in _loaded:
        return _loaded[key]
    folder = cache_dir()
    lib = folder / f"k{key}.so"
    if not lib.exists():
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            src = Path(tmp) / "kernel.c"
            src.write_text(source)
            out = Path(tmp) / "kernel.so"
            proc = subprocess.run([cc, *FLAGS, "-o", str(out), str(src), "-lm"], capture_output=True, text=True)
            if proc.returncode != 0:
                raise BuildError(f"{cc} failed on a generated kernel: {proc.stderr.strip()[:2000]}")
            os.replace(out, lib)  # atomic: a concurrent build of the same key is harmless
    _loaded[key] = ctypes.CDLL(str(lib))
    return _loaded[key]
