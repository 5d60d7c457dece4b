"""`hocbf new-study --system NAME`: a commented study file for a registered system, with its parameters,
dimensions and control bounds filled in, that loads as written (edit the obstacle, controller and goal)."""
from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

from ..errors import ConfigError
from ..registry import lookup, plugins
from . import results

#: controllers shipped for a system plugin (others: write a controller plugin, docs/plugins.md)
SHIPPED_CONTROLLERS = {"unicycle": "go-to-goal", "double-integrator": "go-to-goal"}


def _toml(value: object) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(float(value))
    return f'"{value}"'


def study_template(system_name: str, imports: Sequence[str] = ()) -> str:
    """The TOML text of a new study on the registered system ``system_name``; ``imports`` (the modules that
    register it, ``hocbf new-study --import``) become its ``[study] imports`` line."""
    cls = lookup("systems", system_name)  # an unknown name lists the registered ones
    n, m = int(cls.state_dim), int(cls.control_dim)
    defaults = dict(getattr(cls, "defaults", {}) or {})
    bounds = getattr(cls, "control_bounds", None)
    names = getattr(cls, "state_names", None) or [f"x{i}" for i in range(n)]
    first = next(iter(defaults), None)
    params = "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in defaults.items()) + " }"
    controller = SHIPPED_CONTROLLERS.get(system_name)
    ctrl = (f'name = "{controller}"\nparams = {{ goal = [2.5, 2.5] }}' if controller else
            'name = "my-controller"   # register one: hocbf.register("controllers", "my-controller", MyController)\n'
            'params = {}              # keyword arguments of its constructor (plus system=, if it takes it)')
    low, high = ([-2.5] * min(n, 2), [-1.5] * min(n, 2))
    origin = plugins("systems")[system_name].origin
    lines = [
        f"# A study of the {system_name!r} system ({origin}).",
        f"# State x: {n} entries {list(names)}; control u: {m} entr{'y' if m == 1 else 'ies'}.",
        "# Run it with `hocbf run THIS.toml --quick`, then drop --quick; every key: docs/studies.md.",
        "",
        "[study]",
        f'name = "{re.sub(r"[^A-Za-z0-9_-]+", "-", system_name)}-study"',
        'description = "What this study shows"',
        "seed = 0",
    ]
    if imports:
        lines.append(f"imports = {_toml(list(imports))}   # modules that register plugins: NAME.py next to this "
                     "file, or on the Python path")
    lines += [
        "",
        "[system]",
        f'name = "{system_name}"',
        f"params = {params}   # the NOMINAL model (what the filter believes)",
    ]
    if bounds is not None:
        lines.append(f"control_bounds = {_toml([list(bounds[0]), list(bounds[1])])}   # [low], [high] per input")
    lines += [
        "",
        "[[barriers]]                # h(x, t) >= 0 is safe; one [[barriers]] table per obstacle",
        'name = "circle"',
        "params = { center = [0.0, 0.0], radius = 0.5, position = [0, 1] }   # position: the state entries of (px, py)",
        "K = [1.0, 6.0]              # exponential CBF gains, one per derivative below the relative degree",
        "",
        "[controller]                # the nominal controller the filter makes safe",
        ctrl,
        "",
        "[sampler]                   # the starts: a box over the state entries `position`, the others `fill`",
        'kind = "box"',
        f"low = {_toml(low)}",
        f"high = {_toml(high)}",
        f"position = {list(range(min(n, 2)))}",
    ]
    if n > 2:
        lines.append(f"fill = {_toml([0.0] * n)}   # the other state entries at the start")
    lines += [
        "",
        "[integration]",
        "dt = 0.1                    # the model's time unit",
        "steps = 300",
        "",
        "[evaluation]",
        "starts = 20",
        'methods = ["none", "nominal", "oracle"]   # add "learned" (needs [train]) to learn the model error',
        "",
        "[sweep]                     # the real system differs from the nominal one: one cell per real model",
    ]
    cell = f"{{ name = \"{first}x1.2\", {first} = {_toml(1.2 * float(defaults[first]) if defaults[first] else 0.1)} }}" \
        if first is not None else '{ name = "nominal" }'
    lines.append(f"cells = [{cell}]")
    return "\n".join(lines) + "\n"


def write_study(out: str | Path, text: str, force: bool = False) -> Path:
    """Write the study ``text`` to the file ``out`` (its folders made), atomically; an existing file is replaced
    only with ``force``, a folder never. Errors name the path and what to do."""
    path = Path(out)
    if path.is_dir():
        raise ConfigError(f"--out {out} is a folder; give the study's file name, e.g. {path / 'study.toml'}")
    if path.exists() and not force:
        raise ConfigError(f"{out} exists; pick another path or add --force to replace it")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise ConfigError(f"--out {out} cannot be written: {folder} is a file, not a folder; pick another path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        results.atomic_write(path, lambda fh: fh.write(text), binary=False)
    except OSError as exc:
        raise ConfigError(f"--out {out} cannot be written ({exc.strerror or exc}); pick another path") from None
    return path
