"""Fuzzing the study-file loader: no text or TOML structure crashes it with anything but a `HocbfError`."""
from __future__ import annotations

import copy
import datetime as dt
import math
import tomllib

import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from hocbf import HocbfError
from hocbf.study import Study, load_study, parse_study

FUZZ = settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

#: a valid study (every table the loader knows), the seed of the structured mutations
BASE = {
    "study": {"name": "fuzz", "description": "d", "seed": 1},
    "system": {"name": "unicycle", "params": {"r": 0.1, "L": 0.1, "u": 1.0}, "control_bounds": [[-1.0], [1.0]]},
    "barriers": [{"name": "circle", "params": {"center": [0.0, 0.0], "radius": 1.0}, "K": [1.0, 6.0],
                  "label": "obstacle"},
                 {"name": "moving-circle", "params": {"center": [-2.0, 0.0], "velocity": [0.06, 0.0], "radius": 0.5},
                  "alphas": ["linear", "cubic"], "c": [1.0, 2.0], "relative_degree": 2}],
    "controller": {"name": "go-to-goal", "params": {"goal": [2.5, 2.5], "k": 0.5}},
    "goal": {"center": [2.5, 2.5], "half_width": 0.25, "position": [0, 1]},
    "sampler": {"kind": "box", "low": [-2.5, -2.5], "high": [-1.5, -1.5], "heading": "goal", "heading_std": 0.1,
                "include": [[-2.0, -2.0, 0.7]]},
    "integration": {"dt": 0.2, "steps": 10, "t0": 0.0, "stop_on_goal": True},
    "solver": {"name": "piqp", "policy": "slack", "params": {}, "fast": False},
    "train": {"trajectories": 2, "rounds": 1, "hidden": [8, 8], "epochs": 1},
    "evaluation": {"starts": 2, "seed": 1, "tolerance": 0.01, "methods": ["none", "nominal", "learned"]},
    "sweep": {"cells": [{"name": "slow", "u": 0.7}, {"L": 0.13}],
              "scenarios": [{"name": "one", "barriers": [{"name": "circle", "params": {"radius": 1.0}, "K": [1.0, 6.0]}]}]},
    "plot": {"xlim": [-3.0, 3.0], "ylim": [-3.0, 3.0], "times": [0.0, 1.0], "h_starts": 1},
    "quick": {"max_cells": 1, "train": {"epochs": 1}, "evaluation": {"starts": 1}, "integration": {"steps": 5}},
}

#: a second valid study: the double integrator, listed starts, a grid sweep, two barriers and another solver
BASE_DI = {
    "study": {"name": "fuzz-di", "seed": 0},
    "system": {"name": "double-integrator", "params": {"mass": 1.0, "drag": 0.1}},
    "barriers": [{"name": "ellipse", "params": {"center": [0.0, 0.0], "axes": [1.0, 0.5], "angle": 0.3}, "K": [2.0, 3.0]},
                 {"name": "circle", "params": {"center": [1.0, 1.0], "radius": 0.3}, "c": 1.5}],
    "controller": {"name": "pd", "params": {"goal": [2.0, 2.0], "kp": 0.5, "kd": 1.0}},
    "sampler": {"kind": "list", "states": [[-2.0, -2.0, 0.0, 0.0], [-2.0, -1.5, 0.0, 0.0]], "fill": [0.0, 0.0, 0.0, 0.0]},
    "integration": {"dt": 0.1, "steps": 5, "stop_on_goal": False},
    "solver": {"name": "daqp", "policy": "raise", "params": {"iter_limit": 100}},
    "train": {"trajectories": 2, "rounds": 2, "hidden": [4], "diff_method": "savgol", "diff_window": 5,
              "diff_degree": 2},
    "evaluation": {"starts": 2, "methods": ["nominal", "learned-top", "oracle"]},
    "sweep": {"grid": {"mass": [1.0, 2.0], "drag": [0.0]}},
}
BASES = [BASE, BASE_DI]

#: every value TOML can hold (tomllib gives these Python types), NaN and infinities included
scalars = st.one_of(
    st.integers(-(2**63), 2**63 - 1), st.integers(-3, 3), st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-3, 3), st.booleans(), st.text(max_size=8),
    st.sampled_from(["unicycle", "circle", "goal", "none", "box", "list", "fixed", "slack", "raise", "linear",
                     "cubic", "all", "top", "piqp", "closed-form", "double-integrator", "ellipse", ""]),
    st.datetimes(min_value=dt.datetime(1, 1, 2), max_value=dt.datetime(9999, 12, 30)), st.dates(), st.times())
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) |
                      st.dictionaries(st.text(max_size=6) | st.sampled_from(sorted({k for t in BASE.values()
                                                                                     if isinstance(t, dict)
                                                                                     for k in t})), inner, max_size=3),
                      max_leaves=8)


edge_numbers = st.sampled_from([0, -1, 1, 2, 3, 0.0, -0.5, 1e-300, 1e300, -1e300, math.nan, math.inf, -math.inf, 10**6])
names = st.sampled_from(["unicycle", "double-integrator", "circle", "ellipse", "moving-circle", "go-to-goal", "pd",
                         "heading", "closed-form", "piqp", "daqp", "active-set", "qpsolvers", "linear", "cubic",
                         "goal", "box", "fixed", "list", "none", "nominal", "learned", "oracle", "all", "top",
                         "slack", "raise", "tanh", "float32", "central", "savgol", "nope", ""])


def tweaked(value):
    """A strategy for values like ``value``: numbers at the edges, lists one entry short or long, other names."""
    if isinstance(value, bool):
        return st.booleans() | edge_numbers
    if isinstance(value, (int, float)):
        return edge_numbers
    if isinstance(value, str):
        return names
    if isinstance(value, list):
        if not value:
            return st.lists(edge_numbers, max_size=3)
        return st.one_of(st.just(value[:-1]), st.just(value + value[-1:]), st.just([]),
                         st.integers(0, len(value) - 1).flatmap(
                             lambda i: tweaked(value[i]).map(lambda v: value[:i] + [v] + value[i + 1:])))
    if isinstance(value, dict):
        if not value:
            return st.just({"x": 1.0})
        keys = sorted(value)
        return st.sampled_from(keys).flatmap(lambda k: tweaked(value[k]).map(lambda v: {**value, k: v}))
    return values


def paths(node, prefix=()):
    """Every key path into ``node`` (dict keys and list indices)."""
    yield prefix
    if isinstance(node, dict):
        for key, value in node.items():
            yield from paths(value, (*prefix, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from paths(value, (*prefix, i))


ALL_PATHS = [[p for p in paths(base) if p] for base in BASES]


@st.composite
def mutated(draw):
    """``BASE`` with a few random deletions, replacements and additions."""
    which = draw(st.sampled_from(range(len(BASES))))
    raw = copy.deepcopy(BASES[which])
    for _ in range(draw(st.integers(1, 4))):
        path = draw(st.sampled_from(ALL_PATHS[which]))
        parent = raw
        try:
            for key in path[:-1]:
                parent = parent[key]
            last = path[-1]
            parent[last]  # noqa: B018 (still there after an earlier mutation?)
        except (KeyError, IndexError, TypeError):
            continue
        action = draw(st.sampled_from(["delete", "replace", "add", "tweak", "tweak", "tweak"]))
        if action == "delete":
            del parent[last]
        elif action == "tweak":  # a value of the right kind but a bad size or range: what users get wrong
            parent[last] = draw(tweaked(parent[last]))
        elif action == "replace":
            parent[last] = draw(values)
        elif isinstance(parent[last], dict):
            parent[last][draw(st.text(max_size=6))] = draw(values)
        elif isinstance(parent[last], list):
            parent[last].append(draw(values))
    return raw


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, (int, dt.datetime, dt.date, dt.time)):
        return v.isoformat() if not isinstance(v, int) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{toml_value(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"


fragments = st.one_of(
    st.builds(lambda k, v: f"{k} = {toml_value(v)}", st.sampled_from(["name", "seed", "params", "K", "c", "low", "high",
                                                                     "dt", "steps", "starts", "cells", "kind", "x"]),
              values),
    st.sampled_from(["[study]", "[system]", "[[barriers]]", "[controller]", "[sampler]", "[integration]",
                     "[evaluation]", "[sweep]", "[[sweep.cells]]", "[quick]", "[train]", "[solver]", "[goal]",
                     "[plot]", "[[sweep.scenarios]]", "[[sweep.scenarios.barriers]]", "[study.x]", "[[study]]",
                     'name = "unicycle"', 'name = "circle"', "K = [1.0, 6.0]", "low = [0.0]", "high = [-1.0]"]),
    st.text(max_size=20))


@settings(FUZZ, max_examples=200)
@given(st.lists(fragments, max_size=14))
def test_random_toml_text_fails_only_with_our_error(tmp_path, lines):
    path = tmp_path / "fuzz.toml"
    path.write_text("\n".join(lines), encoding="utf-8")
    try:
        load_study(path)
        load_study(path, quick=True)
    except HocbfError as exc:
        assert str(path) in str(exc)


@settings(FUZZ, max_examples=60)
@given(st.binary(max_size=64))
def test_random_bytes_fail_only_with_our_error(tmp_path, data):
    path = tmp_path / "fuzz.toml"
    path.write_bytes(data)
    try:
        load_study(path)
    except HocbfError as exc:
        assert str(path) in str(exc)


def test_bases_are_valid():
    study = Study(parse_study(BASE, "base.toml", quick=True))
    study.check()
    assert [c.name for c in study.cells] == ["one/slow"]
    study = Study(parse_study(BASE_DI, "base.toml"))
    study.check()
    assert [c.name for c in study.cells] == ["mass=1,drag=0", "mass=2,drag=0"]


@settings(FUZZ, max_examples=300)
@given(mutated())
def test_mutated_study_fails_only_with_our_error(raw):
    """A study whose loading succeeds is then built (plugins, HOCBF chains, training settings) as `hocbf run`
    does before the first cell: that too may only fail with a `HocbfError`."""
    try:
        config = parse_study(raw, "fuzz.toml")
    except HocbfError as exc:
        assert "fuzz.toml" in str(exc)
        event("refused by the loader")
        return
    try:
        parse_study(raw, "fuzz.toml", quick=True)
        Study(config).check()
        event("accepted")
    except HocbfError as exc:
        assert "fuzz.toml" in str(exc), exc
        event("refused when built")


@settings(FUZZ, max_examples=40)
@given(mutated())
def test_a_study_that_loads_round_trips_through_toml(tmp_path, raw):
    """What `parse_study` accepts from a dict it accepts from the same TOML text (the file path of `hocbf run`)."""
    try:
        text = "\n".join(f"{toml_value(k)} = {toml_value(v)}" for k, v in raw.items())
        tomllib.loads(text)
    except (tomllib.TOMLDecodeError, AttributeError, ValueError):
        assume(False)
    path = tmp_path / "fuzz.toml"
    path.write_text(text, encoding="utf-8")
    try:
        load_study(path)
    except HocbfError as exc:
        assert str(path) in str(exc)


def _at(node, path):
    for key in path:
        node = node[key]
    return node


#: every float leaf of the two bases (system parameters, bounds, gains, starts, plugin params ...)
FLOAT_LEAVES = [(which, p) for which, base in enumerate(BASES) for p in ALL_PATHS[which]
                if isinstance(_at(base, p), float)]
#: arrays of tables: their index is part of the key path (``barriers[1]``); other indices are inside a value
TABLE_ARRAYS = ("barriers", "cells", "scenarios")


def _blamed(path) -> str:
    """The key path an error must name for a bad value at ``path``: up to the value, table indices kept."""
    out = ""
    for i, part in enumerate(path):
        if isinstance(part, int):
            if path[i - 1] not in TABLE_ARRAYS:
                break
            out += f"[{part}]"
        else:
            out += f".{part}" if out else part
    return out


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_every_non_finite_float_is_refused_naming_its_key(bad):
    """Issue 14 item 8: a NaN or infinity anywhere a number goes is a ConfigError that names where it is."""
    assert len(FLOAT_LEAVES) > 40
    for which, path in FLOAT_LEAVES:
        raw = copy.deepcopy(BASES[which])
        _at(raw, path[:-1])[path[-1]] = bad
        with pytest.raises(HocbfError) as info:
            Study(parse_study(raw, "nonfinite.toml", quick=path[0] == "quick")).check()
        message = str(info.value)
        assert "finite" in message, (path, message)
        if path[0] != "quick":  # a [quick] value is blamed where it lands (integration.dt, ...) under --quick
            assert f" {_blamed(path)}: must be finite" in message, (path, message)
