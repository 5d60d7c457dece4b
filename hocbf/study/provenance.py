"""Where a published number comes from: the code and the versions that computed it.

`provenance()` is what ``OUT/study.json`` (``provenance``) and the benchmarks' JSON record: the git commit of
the checkout and whether its tracked files had uncommitted changes, a hash of the code itself (every ``.py`` file
of the ``hocbf`` package and of the built-in plugins), hocbf's version (the package metadata, and ``git describe``
in a checkout), and the versions of the libraries that change numbers (`LIBRARIES`; ``None`` where absent).
`differences` says, in words, how a recorded provenance differs from another (the docs' ``--check``).
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import subprocess
from pathlib import Path
from typing import Any

#: distributions whose version changes a study's or a benchmark's numbers (MuJoCo's physics, torch's kernels)
LIBRARIES = ("torch", "mujoco", "gymnasium", "stable-baselines3")
#: the keys whose difference means "other code"
CODE_KEYS = ("code_hash",)


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def code_folders() -> list[Path]:
    """The folders whose ``.py`` files are hashed: the ``hocbf`` package and the built-in plugins' package."""
    folders = [Path(__file__).resolve().parents[1]]
    spec = importlib.util.find_spec("hocbf_plugins")  # located, not imported
    if spec is not None and spec.submodule_search_locations:
        folders += [Path(p).resolve() for p in spec.submodule_search_locations]
    return folders


def code_hash(folders: list[Path] | None = None) -> str:
    """sha256 over the relative path and the bytes of every ``.py`` file under ``folders``, in sorted order."""
    digest = hashlib.sha256()
    for folder in folders if folders is not None else code_folders():
        for path in sorted(folder.rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            digest.update(f"{folder.name}/{path.relative_to(folder).as_posix()}\0".encode())
            digest.update(path.read_bytes())
            digest.update(b"\0")
    return digest.hexdigest()


def _git(root: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_state(root: Path | None = None) -> dict[str, Any]:
    """``git_commit``, ``git_dirty`` (tracked files changed) and ``git_describe`` of the checkout holding hocbf;
    all ``None`` outside a git checkout (an installed wheel)."""
    root = root or Path(__file__).resolve().parents[2]
    commit = _git(root, "rev-parse", "HEAD") if (root / ".git").exists() else None
    if commit is None:
        return {"git_commit": None, "git_dirty": None, "git_describe": None}
    status = _git(root, "status", "--porcelain", "--untracked-files=no")
    return {"git_commit": commit, "git_dirty": None if status is None else bool(status),
            "git_describe": _git(root, "describe", "--always", "--dirty", "--tags")}


def provenance() -> dict[str, Any]:
    """The record: ``hocbf`` (metadata version), ``git_commit``, ``git_dirty``, ``git_describe``, ``code_hash``
    and ``versions`` (`LIBRARIES` → version or ``None``)."""
    return {"hocbf": _version("hocbf"), **git_state(), "code_hash": code_hash(),
            "versions": {name: _version(name) for name in LIBRARIES}}


def _commit(record: dict[str, Any]) -> str:
    commit = record.get("git_commit")
    text = f"commit {commit[:10]}" if isinstance(commit, str) else "no git commit"
    return text + (" with uncommitted changes" if record.get("git_dirty") else "")


def differences(recorded: dict[str, Any] | None, current: dict[str, Any]) -> list[str]:
    """How the numbers ``recorded`` stands for differ in origin from ``current``, one phrase each: ``other code
    (...)``, ``another mujoco (3.14.0 there, 4.1.0 here)``; ``["no provenance recorded ..."]`` for an old record."""
    if not isinstance(recorded, dict) or "code_hash" not in recorded:
        return ["no provenance recorded (computed before hocbf recorded its code and versions)"]
    found = []
    if recorded.get("code_hash") != current.get("code_hash"):
        found.append(f"other code ({_commit(recorded)}, code hash {str(recorded.get('code_hash'))[:12]}; here "
                     f"{_commit(current)}, code hash {str(current.get('code_hash'))[:12]})")
    was, now = recorded.get("versions") or {}, current.get("versions") or {}
    for name in LIBRARIES:
        if was.get(name) != now.get(name):
            found.append(f"another {name} ({was.get(name) or 'absent'} there, {now.get(name) or 'absent'} here)")
    return found


def file_hash(path: str | Path) -> str:
    """sha256 of the bytes of ``path`` (a folder: of its ``.py`` files, by `code_hash`)."""
    path = Path(path)
    if path.is_dir():
        return code_hash([path])
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _module_file(entry: str) -> Path | None:
    """The file (or package folder) of an import entry: a path, or a module name located without importing it."""
    if entry.endswith(".py") or "/" in entry or "\\" in entry:
        return Path(entry) if Path(entry).exists() else None
    try:
        spec = importlib.util.find_spec(entry)
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    if spec.submodule_search_locations:
        return Path(list(spec.submodule_search_locations)[0])
    return Path(spec.origin) if spec.origin and Path(spec.origin).exists() else None


def _files_named(raw: Any, folders: list[Path], key: str = "") -> dict[str, str]:
    """``{value: hash}`` for every string of the study's tables that names an existing file (a policy zip, a
    checkpoint), beside the study or in the working folder; ``study.imports`` aside (`run_inputs` hashes them)."""
    found: dict[str, str] = {}
    if isinstance(raw, dict):
        for k, v in raw.items():
            if f"{key}.{k}".lstrip(".") not in ("study.imports", "study.description"):
                found.update(_files_named(v, folders, f"{key}.{k}"))
    elif isinstance(raw, (list, tuple)):
        for v in raw:
            found.update(_files_named(v, folders, key))
    elif isinstance(raw, str) and raw.strip() and len(raw) < 4096 and "\n" not in raw:
        for folder in folders:
            try:
                path = folder / raw
                if path.is_file():
                    found[raw] = file_hash(path)
                    break
            except (OSError, ValueError):
                continue
    return found


def run_inputs(config: Any) -> dict[str, Any]:
    """What a run of ``config`` reads besides hocbf: ``imports`` (each ``[study] imports``/``--import`` entry →
    the hash of its file, ``None`` where it is not found) and ``files`` (each file the tables name → its hash)."""
    imports = {}
    for entry in getattr(config, "imports", ()) or ():
        where = _module_file(str(entry))
        imports[str(entry)] = None if where is None else file_hash(where)
    source = Path(str(getattr(config, "source", ""))).parent
    folders = list(dict.fromkeys([source.resolve(), Path.cwd().resolve()]))
    return {"imports": imports, "files": _files_named(getattr(config, "raw", {}), folders)}


def input_differences(manifest: dict[str, Any], config: Any) -> list[str]:
    """How the code and files a resumed run would read differ from those of the run in ``manifest``, one
    phrase each (nothing where the manifest recorded none: an older run)."""
    found = []
    was_code = (manifest.get("provenance") or {}).get("code_hash") if isinstance(manifest.get("provenance"),
                                                                                  dict) else None
    if was_code is not None and was_code != code_hash():
        found.append(f"hocbf's or the built-in plugins' code (code hash {str(was_code)[:12]} there, "
                     f"{code_hash()[:12]} here)")
    recorded = manifest.get("inputs")
    if not isinstance(recorded, dict):
        return found
    now = run_inputs(config)
    for kind, what in (("imports", "imported module"), ("files", "file")):
        was, here = recorded.get(kind) or {}, now[kind]
        for name in sorted(set(was) | set(here)):
            if name not in here:
                found.append(f"{what} {name!r} is no longer read")
            elif name not in was:
                found.append(f"{what} {name!r} is new")
            elif was[name] != here[name]:
                found.append(f"{what} {name!r} changed (sha256 {str(was[name])[:12]} there, "
                             f"{str(here[name])[:12]} here)")
    return found
