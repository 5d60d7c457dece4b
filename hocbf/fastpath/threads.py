"""How many threads a generated kernel's loop over states runs on (default 1, ``HOCBF_THREADS``).

Every kernel library holds the count (``hocbf_set_threads``); `set_threads` changes it for the
libraries loaded and those loaded later. The loop runs on threads only for batches large enough
(`codegen.MIN_STATES_PER_THREAD` states per thread, or `codegen.MIN_TILES_PER_THREAD` tiles with a
fused network) and only where the compiler has OpenMP (`cbuild.openmp`). The results are the same
on any number of threads: states are independent. The default is one thread because on small
shared machines other threads stall each other (and libgomp's idle threads spin between calls).
"""
from __future__ import annotations

import ctypes
import os

from ..errors import ConfigError

_threads: list[int] = []


def _from_env() -> int:
    raw = os.environ.get("HOCBF_THREADS", "1")
    try:
        n = int(raw)
    except ValueError:
        raise ConfigError(f"HOCBF_THREADS must be a positive integer, got {raw!r}") from None
    if n < 1:
        raise ConfigError(f"HOCBF_THREADS must be a positive integer, got {raw!r}")
    return n


def get_threads() -> int:
    """The threads a kernel's loop over states runs on (``HOCBF_THREADS``, else 1, until `set_threads`)."""
    if not _threads:
        _threads.append(_from_env())
    return _threads[0]


def set_threads(n: int) -> None:
    """Run every generated kernel's loop over states on ``n`` threads (large batches only; see the module)."""
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ConfigError(f"set_threads takes a positive integer, got {n!r}")
    from .cbuild import _loaded

    _threads[:] = [n]
    for lib in list(_loaded.values()):
        adopt(lib)


def adopt(lib: ctypes.CDLL) -> None:
    """Give ``lib`` the current thread count (a library without the setting is left as it is)."""
    setter = getattr(lib, "hocbf_set_threads", None)
    if setter is not None:
        setter.argtypes, setter.restype = [ctypes.c_int], None
        setter(get_threads())


def describe() -> str:
    """The thread setting, for `FastFilter.describe`."""
    from .cbuild import openmp

    n = get_threads()
    if n == 1:
        return "C loop on 1 thread (hocbf.fastpath.set_threads or HOCBF_THREADS for more)"
    return (f"C loop on {n} threads for large batches" if openmp() else
            f"C loop on 1 thread ({n} asked, but the compiler has no OpenMP)")
