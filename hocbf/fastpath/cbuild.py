"""Compile generated C once per source text, cached on disk, and load it with ctypes.

The cache key is the SHA-256 of the source, the compiler (path and ``--version``), its flags and
the platform (OS, machine, Python ABI), so a changed parameter (which changes the constants in the
source), another compiler or another machine sharing the folder can never load a stale library.
The cache is the user's own: its folder is kept ``0700`` and must belong to the user, and only a library
this cache built is loaded. Each build records the SHA-256 of the ``.so`` beside it (``k<key>.so.sha256``);
before ``dlopen`` (which runs a library's constructors) the library and its record must belong to the user,
be writable by no one else, and match; after it, the library must have the symbols the caller needs (by default
every function the source defines with external linkage, `exported`). Anything else (a truncated, bit-flipped or
planted file, one without the expected symbols) is rebuilt, with a `CacheWarning` where a record existed; a fresh
build without them is a `BuildError`. An unusable cache folder falls back, with a `CacheWarning`, to a private
temporary one.
Set ``HOCBF_CACHE_DIR`` to move the cache, ``HOCBF_CC`` (or ``CC``) to pick the compiler, and
``HOCBF_CFLAGS_STRICT=1`` to build with `STRICT_FLAGS` (``-Wall -Wextra -Werror``, as CI does).

The hand-written C (the prelude, the closed forms, the dense QP) lives in ``hocbf/fastpath/c/*.c``,
read by `c_source`; only what depends on a kernel (its sizes, its straight-line code) is generated.
"""
from __future__ import annotations

import _ctypes
import ctypes
import hashlib
import os
import platform
import re
import shutil
import stat
import subprocess
import sys
import sysconfig
import tempfile
import warnings
from collections.abc import Sequence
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
    """Where compiled kernels are kept (checked, and created ``0700``, by `private_folder`)."""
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


#: C comments, and preprocessor lines with their continuations: stripped before `exported` looks for definitions
_C_NOISE = re.compile(r"/\*.*?\*/|//[^\n]*|^[ \t]*#(?:[^\n]*\\\n)*[^\n]*", re.S | re.M)
#: a function definition at the start of a line: ``type name(params) {`` (the parameters may span lines)
_C_DEFINITION = re.compile(r"^(?P<head>[A-Za-z_][\w \t*]*?[\s*])(?P<name>[A-Za-z_]\w*)\s*\([^;{}]*\)\s*\{", re.M)
#: what a definition's head or name must not be for the function to be exported
_C_NOT_EXPORTED = {"static", "inline", "extern", "typedef", "if", "for", "while", "switch", "return", "else", "do"}


def exported(source: str) -> tuple[str, ...]:
    """The functions ``source`` defines at file scope with external linkage (not ``static``, not ``inline``), in
    order: the symbols a library built from it must have (those the loaders look up, ``hocbf_step`` ...)."""
    text = _C_NOISE.sub("", source)
    names = [m["name"] for m in _C_DEFINITION.finditer(text)
             if not (_C_NOT_EXPORTED & set(m["head"].replace("*", " ").split()) or m["name"] in _C_NOT_EXPORTED)]
    return tuple(dict.fromkeys(names))


def missing_symbols(lib: ctypes.CDLL, symbols: Sequence[str]) -> list[str]:
    """The names of ``symbols`` that ``lib`` does not define."""
    return [name for name in symbols if not hasattr(lib, name)]


def _unload(lib: ctypes.CDLL) -> None:
    """``dlclose`` ``lib`` where the platform has it: a later ``dlopen`` of its path then loads the file there now,
    not this library again."""
    close = getattr(_ctypes, "dlclose", None)
    if close is not None:
        close(lib._handle)


_loaded: dict[str, ctypes.CDLL] = {}
#: the private folder used once the cache folder proved unwritable (for this process)
_fallback: list[Path] = []


def build(source: str, symbols: Sequence[str] | None = None) -> ctypes.CDLL:
    """The shared library of ``source``, compiled on first use and then loaded from the cache; it has ``symbols``
    (``None``: every function ``source`` exports, `exported`), else a cached file is rebuilt and a fresh build is
    a `BuildError`."""
    cc = compiler()
    if cc is None:
        raise BuildError("no C compiler found (set HOCBF_CC or CC, or install gcc)")
    key = cache_key(source, cc)
    if key in _loaded:
        return _loaded[key]
    need = exported(source) if symbols is None else tuple(symbols)
    folder = _fallback[0] if _fallback else cache_dir()
    try:
        lib = _cached(folder, key, source, cc, need)
    except OSError as exc:  # an unwritable or broken cache folder: build privately, once per process
        if _fallback:
            raise BuildError(f"cannot build a kernel in {folder}: {exc}") from exc
        _fallback.append(Path(tempfile.mkdtemp(prefix="hocbf-kernels-")))
        warnings.warn(f"hocbf kernel cache {folder} is not usable ({type(exc).__name__}: {exc}); building in "
                      f"{_fallback[0]} for this process (set HOCBF_CACHE_DIR to a writable folder)", CacheWarning,
                      stacklevel=2)
        lib = _cached(_fallback[0], key, source, cc, need)
    _loaded[key] = lib
    return lib


def _cached(folder: Path, key: str, source: str, cc: str, symbols: Sequence[str] = ()) -> ctypes.CDLL:
    """Load ``k{key}.so`` from ``folder`` where its recorded hash matches and it has ``symbols``, else compile it
    and load what was built."""
    private_folder(folder)
    lib = folder / f"k{key}.so"
    if lib.exists() or lib.is_symlink():
        problem = untrusted(lib)
        if problem is None:
            try:
                loaded = ctypes.CDLL(str(lib))
            except OSError as exc:  # matched its record, yet does not load: rebuild it
                problem = f"it does not load ({exc})"
            else:
                missing = missing_symbols(loaded, symbols)
                if not missing:
                    return loaded
                _unload(loaded)
                # matched its record, yet is another library (replaced, record and all): rebuild it
                problem = (f"it has no symbol {', '.join(missing)}, which the kernel of this source defines: "
                           "not the library built from it")
        if problem != _NO_RECORD:
            warnings.warn(f"hocbf kernel cache: {lib} is not loaded: {problem}; rebuilding it", CacheWarning,
                          stacklevel=3)
        lib.unlink(missing_ok=True)
        _record(lib).unlink(missing_ok=True)
    return _compile(folder, lib, source, cc, symbols)


#: the problem `untrusted` reports for a library this cache did not record (an older cache, a planted file)
_NO_RECORD = "no hash was recorded for it"


def private_folder(folder: Path) -> None:
    """Create ``folder`` ``0700``, or check that it belongs to this user (then made ``0700``); `OSError` if not."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    info = folder.stat()
    if info.st_uid != os.geteuid():
        raise PermissionError(f"{folder} belongs to user id {info.st_uid}, not to this user ({os.geteuid()}): "
                              "a kernel cache is private")
    if stat.S_IMODE(info.st_mode) & 0o077:
        os.chmod(folder, 0o700)  # ours: others may neither plant nor read kernels there


def untrusted(lib: Path) -> str | None:
    """Why ``lib`` must not be loaded (``None``: it is this user's, writable by no one else, and matches the
    SHA-256 recorded when this cache built it)."""
    record = _record(lib)
    for path in (lib, record):
        try:
            info = os.stat(path, follow_symlinks=False)
        except FileNotFoundError:
            return _NO_RECORD if path is record else "it is missing"
        if not stat.S_ISREG(info.st_mode):
            return f"{path.name} is not a plain file"
        if info.st_uid != os.geteuid():
            return f"{path.name} belongs to user id {info.st_uid}, not to this user"
        if stat.S_IMODE(info.st_mode) & 0o022:
            return f"{path.name} is writable by others (mode {stat.S_IMODE(info.st_mode):o})"
    want = record.read_text(encoding="ascii", errors="replace").strip()
    have = _sha256(lib)
    if have != want:
        return f"its SHA-256 {have[:16]}... differs from the one recorded when it was built ({want[:16]}...): " \
               "truncated, damaged or replaced"
    return None


def _record(lib: Path) -> Path:
    return lib.with_name(lib.name + ".sha256")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _compile(folder: Path, lib: Path, source: str, cc: str, symbols: Sequence[str] = ()) -> ctypes.CDLL:
    """Compile ``source`` into ``lib`` (and its hash record), and load the file that was built (with ``symbols``)."""
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        src = Path(tmp) / "kernel.c"
        src.write_text(source)
        out = Path(tmp) / "kernel.so"
        proc = subprocess.run([cc, *flags(cc), "-o", str(out), str(src), "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError(f"{cc} failed on a generated kernel: {proc.stderr.strip()[:2000]}")
        os.chmod(out, 0o700)  # whatever the umask: writable by this user only
        record = Path(tmp) / "kernel.so.sha256"
        record.write_text(_sha256(out) + "\n", encoding="ascii")
        os.chmod(record, 0o600)
        try:
            loaded = ctypes.CDLL(str(out))  # what this process built, whatever a concurrent build writes
        except OSError as exc:
            raise BuildError(f"{cc} built {lib}, but it does not load: {exc}") from exc
        missing = missing_symbols(loaded, symbols)
        if missing:  # not cached: the next call compiles again
            _unload(loaded)
            raise BuildError(f"{cc} built {lib}, but it has no symbol {', '.join(missing)}, which the source "
                             "defines: a compiler (HOCBF_CC or CC) that hides or renames symbols cannot build kernels")
        os.replace(out, lib)  # atomic: a concurrent build of the same key is harmless
        os.replace(record, _record(lib))
    return loaded
