"""The kernel cache loads only what it built (issue 21): a private folder, files of this user writable by no one
else, and a SHA-256 recorded at build time checked before ``dlopen``; anything else is rebuilt, never run."""
from __future__ import annotations

import ctypes
import os
import stat
import warnings
from pathlib import Path

import pytest

from hocbf.fastpath import cbuild

pytestmark = pytest.mark.skipif(cbuild.compiler() is None, reason="no C compiler")
SOURCE = "double twice(double x) { return 2.0 * x; }\n"
#: a valid library under the right name that is not the kernel: it leaves a mark when loaded and has no ``twice``
PLANTED = ('#include <stdio.h>\n__attribute__((constructor)) static void mark(void) {{ FILE* f = fopen("{mark}", "w");'
           ' if (f) {{ fputs("ran", f); fclose(f); }} }}\ndouble other(double x) {{ return 3.0 * x; }}\n')


@pytest.fixture(autouse=True)
def fresh(monkeypatch, tmp_path):
    monkeypatch.setattr(cbuild, "_loaded", {})
    monkeypatch.setattr(cbuild, "_fallback", [])
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path / "kernels"))


def twice(lib: ctypes.CDLL, x: float) -> float:
    fn = lib.twice
    fn.restype, fn.argtypes = ctypes.c_double, [ctypes.c_double]
    return fn(x)


def lib_path(tmp_path: Path) -> Path:
    return tmp_path / "kernels" / f"k{cbuild.cache_key(SOURCE, cbuild.compiler())}.so"


def rebuilt_quietly(monkeypatch) -> float:
    monkeypatch.setattr(cbuild, "_loaded", {})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return twice(cbuild.build(SOURCE), 1.5)


def replace_bytes(path: Path, data: bytes) -> None:
    """``path`` now holds ``data``, in a new file (the loaded one stays mapped untouched)."""
    path.unlink()
    path.write_bytes(data)
    os.chmod(path, 0o700)


def test_the_cache_folder_is_private_and_its_kernels_carry_a_hash(tmp_path, monkeypatch):
    assert twice(cbuild.build(SOURCE), 1.5) == 3.0
    lib = lib_path(tmp_path)
    assert stat.S_IMODE(lib.parent.stat().st_mode) == 0o700
    assert (lib.parent / (lib.name + ".sha256")).read_text().strip() == cbuild._sha256(lib)
    assert cbuild.untrusted(lib) is None
    os.chmod(lib.parent, 0o777)  # loosened by hand: made private again
    assert rebuilt_quietly(monkeypatch) == 3.0 and stat.S_IMODE(lib.parent.stat().st_mode) == 0o700


@pytest.mark.parametrize("umask", [0o002, 0o000])
def test_a_loose_umask_still_gives_kernels_the_cache_loads_again(tmp_path, monkeypatch, umask):
    old = os.umask(umask)
    try:
        cbuild.build(SOURCE)
        inode = lib_path(tmp_path).stat().st_ino
        assert rebuilt_quietly(monkeypatch) == 3.0
    finally:
        os.umask(old)
    assert lib_path(tmp_path).stat().st_ino == inode  # loaded from the cache, not rebuilt


@pytest.mark.parametrize("damage", ["truncated", "bit-flipped", "emptied"])
def test_a_damaged_kernel_is_rebuilt_with_a_named_warning(tmp_path, monkeypatch, damage):
    cbuild.build(SOURCE)
    lib = lib_path(tmp_path)
    data = bytearray(lib.read_bytes())
    if damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "bit-flipped":
        for i in range(len(data) // 3, len(data) // 3 + 64):
            data[i] ^= 0xFF
    else:
        data = bytearray()
    replace_bytes(lib, bytes(data))
    monkeypatch.setattr(cbuild, "_loaded", {})
    with pytest.warns(cbuild.CacheWarning, match=rf"{lib.name} is not loaded: its SHA-256 .* differs .*rebuilding"):
        assert twice(cbuild.build(SOURCE), 1.5) == 3.0
    assert cbuild.untrusted(lib) is None


@pytest.mark.parametrize("record", [False, True])
def test_a_planted_library_never_runs(tmp_path, monkeypatch, record):
    """A valid library with a constructor, under the kernel's name (with or without a forged, matching record
    that someone else wrote): never loaded, so its constructor never runs; the real kernel is built."""
    mark = tmp_path / "mark"
    lib = lib_path(tmp_path)
    lib.parent.mkdir(mode=0o700)
    planted = tmp_path / "planted.so"
    src = tmp_path / "planted.c"
    src.write_text(PLANTED.format(mark=mark))
    assert os.system(f"{cbuild.compiler()} -shared -fPIC -o {planted} {src}") == 0
    lib.write_bytes(planted.read_bytes())
    os.chmod(lib, 0o700)
    if record:
        forged = lib.parent / (lib.name + ".sha256")
        forged.write_text(cbuild._sha256(lib))
        if os.geteuid() == 0:
            os.chown(forged, 12345, 12345)
        else:
            os.chmod(forged, 0o666)
    monkeypatch.setattr(cbuild, "_loaded", {})
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert twice(cbuild.build(SOURCE), 1.5) == 3.0  # the kernel, with its symbol: not the planted `other`
    assert not mark.exists()
    assert any("not loaded" in str(w.message) for w in seen) == record


@pytest.mark.parametrize("who", ["owner", "others-write"])
def test_a_kernel_another_user_owns_or_may_write_is_refused(tmp_path, monkeypatch, who):
    cbuild.build(SOURCE)
    lib = lib_path(tmp_path)
    if who == "owner":
        if os.geteuid() != 0:
            pytest.skip("changing a file's owner needs root")
        os.chown(lib, 12345, 12345)
        match = "belongs to user id 12345"
    else:
        os.chmod(lib, 0o766)
        match = "writable by others"
    assert cbuild.untrusted(lib) is not None
    monkeypatch.setattr(cbuild, "_loaded", {})
    with pytest.warns(cbuild.CacheWarning, match=match):
        assert twice(cbuild.build(SOURCE), 1.5) == 3.0
    assert cbuild.untrusted(lib) is None


def test_a_cache_folder_of_another_user_is_not_used(tmp_path, monkeypatch):
    if os.geteuid() != 0:
        pytest.skip("changing a folder's owner needs root")
    folder = tmp_path / "kernels"
    folder.mkdir()
    os.chmod(folder, 0o777)
    os.chown(folder, 12345, 12345)
    with pytest.warns(cbuild.CacheWarning, match=rf"{folder}.*belongs to user id 12345"):
        assert twice(cbuild.build(SOURCE), 1.5) == 3.0
    assert not list(folder.iterdir()) and cbuild._fallback
    assert stat.S_IMODE(folder.stat().st_mode) == 0o777  # another user's folder: not changed either
