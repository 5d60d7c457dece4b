"""``--import MODULE``, the same on every command: a file ``MODULE.py`` next to the study (or the run folder)
first, then in the current folder, else an importable module; an error lists every place it looked."""
from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from pathlib import Path

from ..errors import ConfigError


def module_file(name: str, folder: Path) -> Path:
    """Where ``name`` would be as a file in ``folder`` (``my_plugins`` → ``folder/my_plugins.py``)."""
    return folder / (name if name.endswith(".py") else f"{name.replace('.', '/')}.py")


def _importable(name: str) -> bool:
    """Whether ``name`` is a module on the Python path (``my.mod``: its parent package is imported to see)."""
    if name.endswith(".py") or "/" in name or "\\" in name:
        return False
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def resolve_imports(names: Sequence[str], folders: Sequence[str | Path | None], option: str = "--import") -> list[str]:
    """``names`` as what `hocbf.study.config.import_modules` imports: the absolute path of ``NAME.py`` in the
    first of ``folders`` that holds it (``None``: the current folder), else the module name if it is
    importable; a `ConfigError` naming each place looked at otherwise."""
    places = list(dict.fromkeys(Path(f).resolve() if f is not None else Path.cwd().resolve() for f in folders))
    out = []
    for name in names:
        found = next((module_file(name, f) for f in places if module_file(name, f).is_file()), None)
        if found is not None:
            out.append(str(found.resolve()))
        elif _importable(name):
            out.append(name)
        else:
            looked = " or ".join(str(module_file(name, f)) for f in places)
            raise ConfigError(f"{option} {name}: no file {looked}, and no module {name!r} on the Python path; "
                              "give a module name or a NAME.py in one of those folders")
    return out
