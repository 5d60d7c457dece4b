"""Compile generated C once per source text, cached on disk, and load it with ctypes.

The cache key is the SHA-256 of the source, the compiler (path and ``--version``), its flags and
the platform (OS, machine, Python ABI), so a changed parameter (which changes the constants in the
source), another compiler or another machine sharing the folder can never load a stale library.
A cached library that does not load (truncated, foreign) is rebuilt; an unwritable cache folder
falls back, with a `CacheWarning`, to a private temporary one.
Set ``HOCBF_CACHE_DIR`` to move the cache, ``HOCBF_CC`` (or ``CC``) to pick the compiler, and
``HOCBF_CFLAGS_STRICT=1`` to build with `STRICT_FLAGS` (``-Wall -Wextra -Werror``, as CI does).

The hand-written C (the prelude, the closed forms, the dense QP) lives in ``hocbf/fastpath/c/*.c``,
read by `c_source`; only what depends on a kernel (its sizes, its straight-line code) is generated.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import warnings
from functools import lru_cache
from pathlib import Path

#: exact IEEE arithmetic (no fused multiply-add, no fast-math), so results match torch to rounding;
#: -O3 vectorizes and clones (the dense QP per constant m, q) but never reassociates a sum without fast-math
FLAGS = ("-O3", "-shared", "-fPIC", "-ffp-contract=off", "-fno-math-errno", "-std=gnu11")
#: added where ``HOCBF_CFLAGS_STRICT=1`` (CI): every kernel, hand-written or generated, compiles without a warning
STRICT_FLAGS = ("-Wall", "-Wextra", "-Werror")
#: the folder of the hand-written C sources (package data)
C_DIR = Path(__file__).with_name("c")


class BuildError(RuntimeError):
    """No C compiler, or the generated C did not compile or load."""


class CacheWarning(UserWarning):
    """The kernel cache folder could not be used; kernels are built in a temporary folder instead."""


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


@lru_cache(maxsize=8)
def compiler_identity(cc: str) -> str:
    """The first line of ``cc --version`` (empty if it prints none): two compilers at one path differ here."""
    try:
        proc = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return ""
    return (proc.stdout or proc.stderr).strip().splitlines()[0] if (proc.stdout or proc.stderr).strip() else ""


def platform_tag() -> str:
    """The OS, machine and Python ABI the libraries are built for."""
    return "|".join([sys.platform, platform.machine(), sys.implementation.cache_tag or "",
                     str(sysconfig.get_config_var("SOABI") or "")])


@lru_cache(maxsize=8)
def _openmp(cc: str) -> bool:
    """Whether ``cc -fopenmp`` builds a shared library (the kernels' loops may then run on threads)."""
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "probe.c"
        src.write_text("int probe(int n) { int s = 0;\n#pragma omp parallel for reduction(+:s)\n"
                       "for (int i = 0; i < n; ++i) s += i;\nreturn s; }\n")
        try:
            proc = subprocess.run([cc, *FLAGS, "-fopenmp", "-o", str(Path(tmp) / "probe.so"), str(src)],
                                  capture_output=True, timeout=60)
        except (OSError, subprocess.SubprocessError):
            return False
        return proc.returncode == 0


def openmp() -> bool:
    """Whether the compiler found has OpenMP."""
    cc = compiler()
    return cc is not None and _openmp(cc)


def c_source(name: str) -> str:
    """The text of the hand-written C file ``hocbf/fastpath/c/<name>``."""
    return (C_DIR / name).read_text(encoding="utf-8")


def strict() -> bool:
    """Whether ``HOCBF_CFLAGS_STRICT`` asks for warnings as errors (`STRICT_FLAGS`)."""
    return os.environ.get("HOCBF_CFLAGS_STRICT", "").strip() not in ("", "0")


def flags(cc: str) -> tuple[str, ...]:
    """`FLAGS`, ``-fopenmp`` where ``cc`` has it, and `STRICT_FLAGS` where `strict`."""
    return FLAGS + (("-fopenmp",) if _openmp(cc) else ()) + (STRICT_FLAGS if strict() else ())


def cache_key(source: str, cc: str) -> str:
    """The cache key of ``source`` compiled by ``cc`` here: 32 hex digits."""
    parts = [source, cc, compiler_identity(cc), platform_tag(), *flags(cc)]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:32]


_loaded: dict[str, ctypes.CDLL] = {}
#: the private folder used once the cache folder proved unwritable (for this process)
_fallback: list[Path] = []


def build(source: str) -> ctypes.CDLL:
    """The shared library of ``source``, compiled on first use and then loaded from the cache."""
    cc = compiler()
    if cc is None:
        raise BuildError("no C compiler found (set HOCBF_CC or CC, or install gcc)")
    key = cache_key(source, cc)
    if key in _loaded:
        return _loaded[key]
    folder = _fallback[0] if _fallback else cache_dir()
    try:
        lib = _cached(folder, key, source, cc)
    except OSError as exc:  # an unwritable or broken cache folder: build privately, once per process
        if _fallback:
            raise BuildError(f"cannot build a kernel in {folder}: {exc}") from exc
        _fallback.append(Path(tempfile.mkdtemp(prefix="hocbf-kernels-")))
        warnings.warn(f"hocbf kernel cache {folder} is not usable ({type(exc).__name__}: {exc}); building in "
                      f"{_fallback[0]} for this process (set HOCBF_CACHE_DIR to a writable folder)", CacheWarning,
                      stacklevel=2)
        lib = _cached(_fallback[0], key, source, cc)
    _loaded[key] = lib
    return lib


def _cached(folder: Path, key: str, source: str, cc: str) -> ctypes.CDLL:
    """Load ``k{key}.so`` from ``folder``, compiling it if absent or if it does not load (then once more)."""
    lib = folder / f"k{key}.so"
    if lib.exists():
        try:
            return ctypes.CDLL(str(lib))
        except OSError:  # truncated or foreign: replace it
            lib.unlink(missing_ok=True)
    _compile(folder, lib, source, cc)
    try:
        return ctypes.CDLL(str(lib))
    except OSError as exc:
        raise BuildError(f"{cc} built {lib}, but it does not load: {exc}") from exc


def _compile(folder: Path, lib: Path, source: str, cc: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        src = Path(tmp) / "kernel.c"
        src.write_text(source)
        out = Path(tmp) / "kernel.so"
        proc = subprocess.run([cc, *flags(cc), "-o", str(out), str(src), "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(f"{cc} failed on a generated kernel: {proc.stderr.strip()[:2000]}")
        os.replace(out, lib)  # atomic: a concurrent build of the same key is harmless
