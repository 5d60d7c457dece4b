"""Plugin look-up: entry-point groups ``hocbf.<group>`` plus programmatic `register`."""
from __future__ import annotations

import difflib
import inspect
import warnings
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from .errors import ConfigError, UnknownPluginError

class PluginConflictWarning(UserWarning):
    """Two installed distributions declare the same plugin name in one group."""


#: every plugin group, each read from the entry point group ``hocbf.<group>`` (``accelerators``: the factories of
#: `SafetyFilter(fast=...)`, `hocbf.accelerator`)
GROUPS = ("systems", "barriers", "controllers", "solvers", "class_k", "residuals", "plants", "accelerators")


@dataclass
class PluginInfo:
    """One registered plugin: its group, name, where it comes from, and the loaded object."""

    group: str
    name: str
    origin: str
    obj: Any = None
    entry_point: metadata.EntryPoint | None = None

    def load(self) -> Any:
        if self.obj is None and self.entry_point is not None:
            try:
                self.obj = self.entry_point.load()
            except Exception as exc:  # a broken third-party plugin must say which one
                raise ConfigError(
                    f"plugin {self.group}/{self.name} ({self.origin}) failed to import: {exc}"
                ) from exc
        return self.obj


_registered: dict[str, dict[str, PluginInfo]] = {g: {} for g in GROUPS}
_entry_points: dict[str, dict[str, PluginInfo]] = {}


def _check_group(group: str) -> None:
    if group not in GROUPS:
        raise UnknownPluginError(f"unknown plugin group {group!r}; the groups are {list(GROUPS)}")


def _from_entry_points(group: str) -> dict[str, PluginInfo]:
    if group not in _entry_points:
        found: dict[str, PluginInfo] = {}
        for ep in metadata.entry_points(group=f"hocbf.{group}"):
            dist = getattr(ep, "dist", None)
            where = f"{dist.name} {dist.version}" if dist is not None else "entry point"
            info = PluginInfo(group, ep.name, f"{where}: {ep.value}", entry_point=ep)
            if ep.name in found and found[ep.name].origin != info.origin:
                warnings.warn(f"two packages register {group} plugin {ep.name!r}: {found[ep.name].origin} and "
                              f"{info.origin}; using the first (uninstall one, or rename its entry point)",
                              PluginConflictWarning, stacklevel=3)
                continue
            found[ep.name] = info
        _entry_points[group] = found
    return _entry_points[group]


def plugins(group: str) -> dict[str, PluginInfo]:
    """Every plugin of ``group`` by name (programmatic registrations override entry points)."""
    _check_group(group)
    return {**_from_entry_points(group), **_registered[group]}


def register(group: str, name: str, obj: Any) -> None:
    """Register ``obj`` (a class or factory) as plugin ``name`` of ``group``, e.g. in a notebook."""
    _check_group(group)
    if not callable(obj):
        raise ConfigError(f"plugin {group}/{name} must be a class or a callable, got {obj!r}")
    module = getattr(obj, "__module__", "?")
    _registered[group][name] = PluginInfo(group, name, f"register(): {module}.{getattr(obj, '__qualname__', obj)}", obj)


def unregister(group: str, name: str) -> None:
    """Remove a programmatic registration (entry points stay)."""
    _check_group(group)
    _registered[group].pop(name, None)


def lookup(group: str, name: str) -> Any:
    """The class or factory registered as ``name`` in ``group``; an unknown name lists the known ones."""
    known = plugins(group)
    if name not in known:
        near = difflib.get_close_matches(name, known, n=3)
        hint = f" (did you mean {' or '.join(map(repr, near))}?)" if near else ""
        raise UnknownPluginError(
            f"no {group} plugin named {name!r}{hint}; registered {group}: {sorted(known) or 'none'} (a plugin is "
            f"an entry point of an installed package, or hocbf.register({group!r}, name, obj) "
            "in this process)"
        )
    return known[name].load()


def make(group: str, name: str, /, **kwargs: Any) -> Any:
    """Build plugin ``name`` of ``group`` with ``kwargs``; the object remembers its ``plugin_name``."""
    factory = lookup(group, name)
    try:  # only a call that does not fit the signature is the user's error; one raised inside is the plugin's
        signature = inspect.signature(factory)
    except (TypeError, ValueError):  # no signature to check (a builtin): the call itself decides
        signature = None
    if signature is not None:
        try:
            signature.bind(**kwargs)
        except TypeError as exc:  # a missing or unknown argument
            raise ConfigError(f"{group} plugin {name!r}: {exc}") from exc
    obj = factory(**kwargs)
    try:
        obj.plugin_name = name
    except AttributeError:
        pass
    return obj


def make_system(name: str, /, **kwargs: Any) -> Any:
    """``make("systems", name, **kwargs)``: e.g. ``make_system("unicycle", r=0.1, L=0.1, u=1.0)``."""
    return make("systems", name, **kwargs)


def make_barrier(name: str, /, **kwargs: Any) -> Any:
    """``make("barriers", name, **kwargs)``: e.g. ``make_barrier("circle", center=(0, 0), radius=1.5)``."""
    return make("barriers", name, **kwargs)


def make_controller(name: str, /, **kwargs: Any) -> Any:
    """``make("controllers", name, **kwargs)``."""
    return make("controllers", name, **kwargs)


def make_solver(name: str, /, **kwargs: Any) -> Any:
    """``make("solvers", name, **kwargs)``: a `QPBackend`."""
    return make("solvers", name, **kwargs)


def make_plant(name: str, /, **kwargs: Any) -> Any:
    """``make("plants", name, **kwargs)``: a `hocbf.plant.Plant`, e.g. ``make_plant("model", system="unicycle")``."""
    return make("plants", name, **kwargs)
