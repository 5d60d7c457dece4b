"""The fast path's kernel cache: a corrupt library is rebuilt, an unusable folder falls back with a warning,
and the key holds the compiler and the platform."""
from __future__ import annotations

import ctypes
import warnings

import pytest

from hocbf.fastpath import cbuild

pytestmark = pytest.mark.skipif(cbuild.compiler() is None, reason="no C compiler")
SOURCE = "double twice(double x) { return 2.0 * x; }\n"


@pytest.fixture(autouse=True)
def fresh(monkeypatch, tmp_path):
    monkeypatch.setattr(cbuild, "_loaded", {})
    monkeypatch.setattr(cbuild, "_fallback", [])
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path / "kernels"))


def twice(lib: ctypes.CDLL, x: float) -> float:
    fn = lib.twice
    fn.restype, fn.argtypes = ctypes.c_double, [ctypes.c_double]
    return fn(x)


@pytest.mark.parametrize("damage", [b"", b"not an ELF file", b"\x7fELF" + b"\0" * 60])
def test_corrupt_cached_library_is_rebuilt(tmp_path, monkeypatch, damage):
    lib = tmp_path / "kernels" / f"k{cbuild.cache_key(SOURCE, cbuild.compiler())}.so"
    lib.parent.mkdir()
    lib.write_bytes(damage)  # a truncated or foreign file under the right name: ctypes cannot load it
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert twice(cbuild.build(SOURCE), 1.5) == 3.0
    assert lib.stat().st_size > len(damage)


def test_unwritable_cache_folder_falls_back_with_a_warning(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("a regular file where the cache folder would be")
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(blocker / "kernels"))
    with pytest.warns(cbuild.CacheWarning, match=f"{blocker / 'kernels'}.*HOCBF_CACHE_DIR"):
        assert twice(cbuild.build(SOURCE), 2.0) == 4.0
    (folder,) = cbuild._fallback
    assert list(folder.glob("k*.so")) and not (blocker / "kernels").exists()
    monkeypatch.setattr(cbuild, "_loaded", {})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per process, then the fallback folder is the cache
        assert twice(cbuild.build(SOURCE), 3.0) == 6.0


def test_cache_key_holds_the_compiler_and_the_platform(monkeypatch):
    cc = cbuild.compiler()
    base = cbuild.cache_key(SOURCE, cc)
    assert cbuild.cache_key(SOURCE, cc) == base and cbuild.cache_key(SOURCE + " ", cc) != base
    assert cbuild.compiler_identity(cc)  # e.g. "gcc (Debian 12.2.0-14) 12.2.0"
    monkeypatch.setattr(cbuild, "platform_tag", lambda: "other-os|other-machine|cpython-399|")
    assert cbuild.cache_key(SOURCE, cc) != base
    monkeypatch.undo()
    monkeypatch.setattr(cbuild, "compiler_identity", lambda cc: "gcc 99.0")
    assert cbuild.cache_key(SOURCE, cc) != base
