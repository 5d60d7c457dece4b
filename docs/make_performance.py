"""Regenerate the tables of ``docs/performance.md`` from the benchmarks, so that the page cannot contradict them:
``python docs/make_performance.py [--run [--no-study]] [--json benchmarks/results.json] [--check]``.

``--run`` first runs ``python -m pytest benchmarks --benchmark-only --benchmark-json=JSON`` (``--no-study``
leaves out the study benchmark, minutes); then every ``<!-- generated: bench:PART -->`` block of the page is
rewritten from the JSON (`KINDS`): ``bench:machine`` (CPU, cores, load average, torch, commit, and the JSON's ``provenance``: code hash and
library versions),
``bench:targets`` (every benchmark with a target, met or not) and ``bench:groups`` (a table per group: each
benchmark's median, time per state, rate, speed-up over the group's baseline, target, met and its other
``extra_info``). A group not in `GROUPS` gets the same table under its own name. The output says when the JSON
comes from other code or other library versions than this checkout's; ``--check`` fails on another version.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_results import NOTES, ROOT, Options, keys_of, provenance_notes, regenerate  # noqa: E402

JSON = ROOT / "benchmarks" / "results.json"
PAGE = "performance.md"
#: what a group measures, by the start of its name (the longest match wins); other groups show their name only
GROUPS = {
    "1-single-state": "Experiment 1 (unicycle + circle, ECBF `K = [1, 6]`), one state: a whole `filt(x, t)` call, "
                      "Python included. Baseline: the autodiff filter.",
    "1-setup": "Set-up, from a built filter to its first fast call (cold: an empty kernel cache, so trace + "
               "compile + validation). Baseline: the autodiff filter's first call.",
    "2-batched": "Experiment 1, one call on a batch of states. Baseline: the autodiff filter.",
    "3-multi": "Experiment 2 (three barriers + the input box). Baseline: autodiff rows + `daqp`.",
    "4-rollout-exp3": "`simulate`, 50 starts × 1000 steps of experiment 3 (real `u = 0.7`), the nominal filter. "
                      "Baseline: the autodiff filter.",
    "4-rollout-exp3-learned": "The same rollout with the learned filter (the paper's 2×200 tanh MLP residual).",
    "5-study-exp3": "`hocbf run studies/experiment3.toml` end to end (training included), in a subprocess, one "
                    "round. Baseline: the study with the fast path off.",
    "10-": "The default `SafetyFilter(system, cbfs, controller)` on several rows (`benchmarks/problems.py`), "
           "against cbfpy where it is installed.",
    "dense-qp": "The fused dense QP (Goldfarb–Idnani) on `q` rows. Baseline: `daqp`.",
    "jet": "The autodiff jet (the Lie derivatives of the HOCBF chain).",
    "learned-setup": "Set-up of a filter with learned residuals.",
    "params-update": "A filter's run-time parameters changed between calls (`params=`).",
    "plant-model": "The `model` plant (the unicycle's RK4), 50 robots, `dt = 0.2`: bare (the baseline) and wrapped.",
    "plant-mujoco": "The `mujoco-unicycle` robot, 50 robots, `dt = 0.2` (10 engine steps each): bare and wrapped.",
}
#: extra_info keys the table has columns for (the rest go to "notes")
SHOWN = {"states", "baseline", "target", "us_per_state", "rate", "speedup", "target_met"}


def si(value: float) -> str:
    """``1.92e7`` style, 3 significant digits; ``-`` for None/NaN."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.3g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def seconds(value: float) -> str:
    """A duration in the unit that reads best: ``8.05 us``, ``2.36 ms``, ``25.7 s``."""
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9)):
        if value >= scale or unit == "ns":
            return f"{value / scale:.3g} {unit}"
    return "-"


def target_text(target: dict[str, Any] | None) -> str:
    target = target or {}
    if "max_us_per_state" in target:
        return f"<= {target['max_us_per_state']:g} us/state"
    if "min_rate" in target:
        return f">= {si(target['min_rate'])}/s"
    if "max_seconds" in target:
        return f"<= {target['max_seconds']:g} s"
    if "max_overhead" in target:
        return f"<= +{target['max_overhead']:.0%} over the baseline (paired)"
    return ""


def met_text(met: bool | None) -> str:
    return {True: "yes", False: "**no**", None: ""}[met]


def cell(text: Any) -> str:
    """Text safe inside a markdown table cell."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def notes(info: dict[str, Any]) -> str:
    """The other extra_info entries, ``key: value``; long texts (``describe()``) left out."""
    parts = []
    for key, value in info.items():
        if key in SHOWN or value is None:
            continue
        if isinstance(value, float):
            parts.append(f"{key}: {si(value)}")
        elif isinstance(value, (bool, int)) or (isinstance(value, str) and len(value) <= 60 and "\n" not in value):
            parts.append(f"{key}: {value}")
    return cell("; ".join(parts))


def group_order(name: str) -> tuple[float, str]:
    """Numbered groups first, in number order (``2-`` before ``10-``), then the rest by name."""
    m = re.match(r"(\d+)-", name)
    return (int(m.group(1)) if m else math.inf, name)


def describe_group(name: str) -> str:
    match = max((p for p in GROUPS if name.startswith(p)), key=len, default=None)
    return GROUPS[match] if match else ""


def rows_of(data: dict[str, Any]) -> list[dict[str, Any]]:
    """One dict per benchmark: group, name, median (s) and its extra_info (the figures conftest.py adds)."""
    rows = []
    for bench in data.get("benchmarks", []):
        info = dict(bench.get("extra_info") or {})
        median = bench["stats"]["median"]
        states = info.get("states", 1) or 1
        info.setdefault("us_per_state", 1e6 * median / states)
        info.setdefault("rate", states / median if median else None)
        rows.append({"group": str(bench.get("group")), "name": bench["name"], "median": median, "info": info})
    return rows


def short(name: str) -> str:
    """A benchmark's name without its ``test_`` prefix, markdown-safe."""
    return cell(name[5:] if name.startswith("test_") else name)


def groups_block(data: dict[str, Any]) -> str:
    """A heading, its description and a table per group, groups in `group_order`, fastest first. A group of
    one-state calls has no per-state columns (its median is the time per state)."""
    by_group: dict[str, list[dict[str, Any]]] = {}
    for row in rows_of(data):
        by_group.setdefault(row["group"], []).append(row)
    out = []
    for group in sorted(by_group, key=group_order):
        rows = sorted(by_group[group], key=lambda r: -(r["info"].get("rate") or 0))
        per_state = any((r["info"].get("states") or 1) != 1 for r in rows)
        out += [f"#### `{group}`", ""]
        if describe_group(group):
            out += [describe_group(group), ""]
        out += ["| benchmark | median | " + ("us / state | state-steps/s | " if per_state else "")
                + "speed-up | target | met | notes |",
                "| --- | --- | " + ("--- | --- | " if per_state else "") + "--- | --- | --- | --- |"]
        for r in rows:
            info = r["info"]
            speed = "baseline" if info.get("baseline") else (f"{si(info['speedup'])}x" if info.get("speedup") else "-")
            figures = f"{si(info.get('us_per_state'))} | {si(info.get('rate'))} | " if per_state else ""
            out.append(f"| {short(r['name'])} | {seconds(r['median'])} | {figures}{speed} | "
                       f"{target_text(info.get('target'))} | {met_text(info.get('target_met'))} | {notes(info)} |")
        out.append("")
    return "\n".join(out) if out else "*No benchmarks in the JSON.*\n"


def targets_block(data: dict[str, Any]) -> str:
    """Every benchmark with a target: what it is, what was measured, met or not."""
    lines = ["| group | benchmark | target | measured | met |", "| --- | --- | --- | --- | --- |"]
    for r in sorted(rows_of(data), key=lambda r: (group_order(r["group"]), r["name"])):
        target = r["info"].get("target") or {}
        if not target:
            continue
        measured = (f"{si(r['info']['us_per_state'])} us/state" if "max_us_per_state" in target else
                    f"{si(r['info']['rate'])}/s" if "min_rate" in target else
                    f"{r['info'].get('overhead_vs_bare', float('nan')):+.0%}" if "max_overhead" in target else
                    seconds(r["median"]))
        lines.append(f"| `{cell(r['group'])}` | {short(r['name'])} | {target_text(target)} | {measured} | "
                     f"{met_text(r['info'].get('target_met'))} |")
    return "\n".join(lines) + "\n"


def machine_block(data: dict[str, Any]) -> str:
    """The machine, software and commit the JSON was measured on, as a two-column table."""
    m, c = data.get("machine_info") or {}, data.get("commit_info") or {}
    cpu = m.get("cpu") or {}

    def load(key: str) -> str:
        v = m.get(key)
        return " / ".join(f"{x:.2f}" for x in v) if isinstance(v, (list, tuple)) else "not recorded"

    commit = c.get("id", "?")[:10] + (" (with uncommitted changes)" if c.get("dirty") else "")
    rows = [("measured", data.get("datetime", "?")),
            ("CPU", f"{cpu.get('brand_raw', m.get('processor') or '?')}, {cpu.get('hz_actual_friendly', '?')}"),
            ("cores", cpu.get("count", "?")),
            ("load average (1 / 5 / 15 min) at the start", load("load_start")),
            ("load average (1 / 5 / 15 min) at the end", load("load_end")),
            ("system", f"{m.get('system', '?')} {m.get('release', '')}".strip()),
            ("Python", f"{m.get('python_implementation', '')} {m.get('python_version', '?')}".strip()),
            ("torch", f"{m.get('torch', 'not recorded')}, {m.get('torch_threads', '?')} thread(s)"),
            ("C compiler", m.get("cc", "not recorded")),
            ("commit", f"`{commit}` on {c.get('branch', '?')}, {c.get('time', '?')}"),
            ("pytest-benchmark", data.get("version", "?"))]
    prov = data.get("provenance")
    if isinstance(prov, dict):  # JSONs from before the record have none (the page then shows no such rows)
        versions = prov.get("versions") or {}
        rows += [("code", f"hocbf {prov.get('git_describe') or prov.get('hocbf') or '?'}, code hash "
                          f"`{str(prov.get('code_hash'))[:12]}`"),
                 ("libraries", ", ".join(f"{k} {v or 'absent'}" for k, v in versions.items()))]
    return "\n".join(["| the run | |", "| --- | --- |"] + [f"| {k} | {cell(v)} |" for k, v in rows]) + "\n"


#: ``bench:PART`` → text from the benchmark JSON
KINDS: dict[str, Callable[[dict[str, Any]], str]] = {
    "machine": machine_block, "targets": targets_block, "groups": groups_block}


def key_problem(key: str) -> str | None:
    """Why ``key`` cannot be generated here, or None."""
    kind, _, part = key.partition(":")
    if kind != "bench" or part not in KINDS:
        return f"unknown key (known: {', '.join('bench:' + k for k in KINDS)})"
    return None


def read_json(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise SystemExit(f"no {path}: run the benchmarks first (`python docs/make_performance.py --run`)")
    return json.loads(path.read_text())


def performance_blocks(keys: list[str], data: dict[str, Any]) -> dict[str, str]:
    """Every ``bench:PART`` key → its text from ``data`` (the benchmark JSON)."""
    for key in keys:
        if key_problem(key):
            raise SystemExit(f"{PAGE}: <!-- generated: {key} -->: {key_problem(key)}")
    NOTES.extend(provenance_notes({"the benchmarks' JSON": data.get("provenance")}))
    return {key: KINDS[key.partition(":")[2]](data) for key in keys}


def run_benchmarks(json_path: Path, study: bool, extra: list[str]) -> None:
    """``pytest benchmarks --benchmark-only --benchmark-json=...`` (without the study benchmark: ``-k``); the JSON
    replaces ``json_path`` only when the run succeeded."""
    fresh = json_path.with_name(json_path.name + ".new")
    cmd = [sys.executable, "-m", "pytest", "-n", "0", "benchmarks", "--benchmark-only", f"--benchmark-json={fresh}",
           "-p", "no:cacheprovider", *([] if study else ["-k", "not study"]), *extra]
    print("running:", " ".join(cmd), flush=True)
    result = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if result.returncode != 0 or not fresh.exists():
        fresh.unlink(missing_ok=True)
        raise SystemExit(f"the benchmarks failed (exit {result.returncode}); {json_path} and {PAGE} are unchanged")
    fresh.replace(json_path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=f"Regenerate docs/{PAGE} from the benchmarks' JSON.")
    p.add_argument("--run", action="store_true", help="run the benchmarks first (tens of minutes with the study)")
    p.add_argument("--no-study", action="store_true", help="with --run: leave out the study benchmark")
    p.add_argument("--json", type=Path, default=JSON, help="the benchmarks' JSON (default: benchmarks/results.json)")
    p.add_argument("--check", action="store_true", help="only say whether the page is out of date (exit 1)")
    p.add_argument("pytest_args", nargs="*", help="after --: more pytest arguments for --run "
                   "(e.g. -- --benchmark-timer time.process_time)")
    args = p.parse_args(argv)
    if args.run:
        run_benchmarks(args.json, not args.no_study, args.pytest_args)
    data = read_json(args.json)
    stale = regenerate([PAGE], {PAGE: lambda keys, options, text: performance_blocks(keys, data)},
                       Options(), args.check)
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
