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
