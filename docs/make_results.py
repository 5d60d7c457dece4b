"""Regenerate every results table of the docs pages from the study runs, so that a page cannot contradict the
study files:  ``python docs/make_results.py [PAGE ...] [--run | --run-missing] [--check] [--keep] [--runs runs]``.

A page holds ``<!-- generated: KEY -->`` … ``<!-- /generated -->`` blocks. ``KEY`` is ``KIND:NAMES[:COLUMN]``,
``NAMES`` one study or several joined by ``,``; each name is the run ``runs/NAME`` of ``studies/NAME.toml``
(``hocbf run studies/NAME.toml --out runs/NAME``), refused when that run is of another version of the study
file or of ``--quick`` (its fingerprint). The kinds (`KINDS`):

- ``results:NAME``: one row per (cell, method), the columns ``hocbf run`` prints;
- ``pivot:NAMES[:COLUMN]``: cells × methods of ``COLUMN`` (default ``safe_rate``: the strict rate, the tolerant
  one in brackets where it differs; ``unsafe``: unsafe starts, the goal rate in brackets; any other column);
- ``cost:NAMES``: wall time, CPU time, peak memory and load average of each run (the manifest's ``cost``).

Each run's manifest records its ``provenance`` (the git commit, uncommitted changes, a hash of the code, the
versions of torch, mujoco, gymnasium and SB3: `hocbf.study.provenance`). Under each page the output says which of
its runs come from other code or other versions than this checkout's, and ``--check`` fails where a version
differs (MuJoCo's physics, torch's kernels: the numbers would not reproduce here), as for a page out of date.

The figures a page shows as ``img/NAME-FIGURE.png`` (FIGURE a file that ``hocbf plot runs/NAME`` writes) are
copied from the runs. ``docs/make_performance.py`` does the same for ``performance.md`` from the benchmarks.
"""
from __future__ import annotations

import argparse
import re
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
DOCS, STUDIES = ROOT / "docs", ROOT / "studies"
BLOCK = re.compile(r"(<!-- generated: (?P<key>[\w:.,=+/-]+) -->\n)(?P<body>.*?)(<!-- /generated -->)", re.S)
IMAGE = re.compile(r"\]\(img/(?P<file>[^)\s]+\.png)\)")
#: the pages whose blocks this file generates
PAGES = ("results.md", "plants.md", "rl.md")


@dataclass(frozen=True)
class Options:
    """How to regenerate: the runs' root, which studies to run first, whether to copy figures, keep missing."""

    runs: Path = ROOT / "runs"
    run: str = "no"  # "no", "missing" (runs missing or of another version), "all"
    figures: bool = True
    keep: bool = False  # a missing or stale run leaves its blocks as they are (with a warning)


@dataclass(frozen=True)
class Run:
    """One study run: its results table and manifest."""

    table: pd.DataFrame
    manifest: dict[str, Any]


# --- formatting -----------------------------------------------------------------------------------------------

def percent(v: float) -> str:
    from hocbf.study.style import percent as fmt

    return fmt(float(v))


def number(v: float) -> str:
    return "-" if pd.isna(v) else f"{v:+.3g}".replace("-", "−")


def count(v: Any) -> str:
    return "-" if pd.isna(v) else str(int(v))


RATES = ("safe_rate", "safe_rate_tol", "goal_rate", "margin_coverage", "margin_coverage_achieved", "margin_exceeded")
COUNTS = ("trajectories", "unsafe", "qp_infeasible", "qp_infeasible_steps", "margin_n")
#: columns that are never negative: no sign
UNSIGNED = ("residual_rmse", "margin", "mean_steps", "train_seconds", "eval_seconds", "diff_window")


def cell_value(row: pd.Series, column: str) -> str:
    """One value of ``row`` as the tables print it: rates in percent, counts as integers, the rest signed."""
    if column not in row:
        return "-"
    v = row[column]
    if column in RATES:
        return percent(v)
    if column in COUNTS:
        return count(v)
    if column in UNSIGNED and not pd.isna(v):
        return f"{float(v):.3g}"
    return number(v) if isinstance(v, (int, float)) or pd.isna(v) else str(v)


def note(row: pd.Series) -> str:
    """Why a row has no numbers: ``no model`` (the oracle on a plant without one), ``failed: ...``, or ''."""
    if str(row.get("status", "ok")) not in ("ok", "nan"):
        return f"failed: {str(row.get('error', ''))[:80]}"
    text = row.get("note")
    if isinstance(text, str) and text:
        return "no model" if "no model" in text else text
    return ""


def cell_label(cell: Any) -> str:
    """A cell's name without the tables of its swept keys: ``plant.noise_std=0,train.diff_method=central`` →
    ``noise_std=0, diff_method=central``."""
    parts = str(cell).split(",")
    if not all("=" in part for part in parts):
        return str(cell)
    return ", ".join(key.rsplit(".", 1)[-1] + "=" + value for key, _, value in (p.partition("=") for p in parts))


def duration(seconds: float) -> str:
    """``43 s``, ``9 min 7 s``, ``1 h 3 min``."""
    s = round(float(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {s % 3600 // 60} min"


# --- the block kinds ------------------------------------------------------------------------------------------

def results_table(table: pd.DataFrame) -> str:
    """One markdown row per (cell, method): the same numbers, and the same percent format, as ``hocbf run``."""
    notes = [note(r) for _, r in table.iterrows()]
    extra = " note |" if any(notes) else ""
    lines = ["| cell | method | unsafe / starts | safe rate | safe rate (tol) | goal rate | min h | "
             "QP-infeasible rollouts |" + extra,
             "| --- | --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if extra else "")]
    for (_, r), text in zip(table.iterrows(), notes):
        starts = "-" if pd.isna(r["unsafe"]) else f"{int(r['unsafe'])} / {int(r['trajectories'])}"
        lines.append(f"| {cell_label(r['cell'])} | {r['method']} | {starts} | {percent(r['safe_rate'])} | "
                     f"{percent(r['safe_rate_tol'])} | {percent(r['goal_rate'])} | {number(r['min_h'])} | "
                     f"{cell_value(r, 'qp_infeasible')} |" + (f" {text} |" if extra else ""))
    return "\n".join(lines) + "\n"


def pivot_value(row: pd.Series, column: str) -> str:
    """One cell of a pivot: ``safe_rate`` with the tolerant rate in brackets where it differs, ``unsafe`` with
    the goal rate in brackets, any other column alone; the row's note where it has no numbers."""
    if note(row) and pd.isna(row.get("safe_rate")):
        return note(row)
    if column == "safe_rate":
        strict, tol = percent(row["safe_rate"]), percent(row["safe_rate_tol"])
        return strict if tol == strict else f"{strict} ({tol})"
    if column == "unsafe":
        goal = percent(row["goal_rate"])
        return count(row["unsafe"]) + ("" if goal == "-" else f" ({goal})")
    return cell_value(row, column)


def pivot_table(tables: dict[str, pd.DataFrame], column: str = "safe_rate") -> str:
    """Cells × methods of ``column``, for one study or several (then a first column names the study)."""
    methods: list[str] = []
    for table in tables.values():
        methods += [m for m in dict.fromkeys(table["method"]) if m not in methods]
    several = len(tables) > 1
    head = (["study"] if several else []) + ["cell"] + methods
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    for name, table in tables.items():
        for cell, group in table.groupby("cell", sort=False):
            by_method = {r["method"]: r for _, r in group.iterrows()}
            values = [pivot_value(by_method[m], column) if m in by_method else "" for m in methods]
            lines.append("| " + " | ".join(([name] if several else []) + [cell_label(cell)] + values) + " |")
    return "\n".join(lines) + "\n"


def cost_table(manifests: dict[str, dict[str, Any] | None]) -> str:
    """Per study: its command, cells, wall time, CPU time, peak memory and load average (from ``cost``)."""
    lines = ["| study | command | cells | wall time | CPU time | peak memory | load average (start → end) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, manifest in manifests.items():
        command = f"`hocbf run studies/{name}.toml`"
        if manifest is None:  # only with --keep
            lines.append(f"| {name} | {command} | - | no current run | | | |")
            continue
        cost = manifest.get("cost")
        if not isinstance(cost, dict):
            lines.append(f"| {name} | {command} | - | not recorded (a run older than the cost record) | | | |")
            continue
        cells = f"{cost['cells']}" + (" (resumed)" if cost.get("resumed") else "")
        load = f"{cost['load_start'][0]:.1f} → {cost['load_end'][0]:.1f} ({cost.get('cpus', '?')} cores)"
        lines.append(f"| {name} | {command} | {cells} | {duration(cost['wall_s'])} | {duration(cost['cpu_s'])} | "
                     f"{cost['peak_rss_mib'] / 1024:.2f} GiB | {load} |")
    return "\n".join(lines) + "\n"


def parse_key(key: str) -> tuple[str, list[str], str | None]:
    """``KIND:NAMES[:COLUMN]`` → (kind, study names, column or None)."""
    kind, _, rest = key.partition(":")
    names, _, column = rest.partition(":")
    return kind, [n for n in names.split(",") if n], column or None


def _results(runs: dict[str, Run], names: list[str], column: str | None) -> str:
    if len(names) != 1 or column:
        raise ValueError("results:NAME takes one study and no column")
    return results_table(runs[names[0]].table)


def _pivot(runs: dict[str, Run], names: list[str], column: str | None) -> str:
    return pivot_table({n: runs[n].table for n in names}, column or "safe_rate")


def _cost(runs: dict[str, Run], names: list[str], column: str | None) -> str:
    if column:
        raise ValueError("cost:NAMES takes no column")
    return cost_table({n: runs[n].manifest if n in runs else None for n in names})


#: block kind → text from the runs of its studies
KINDS: dict[str, Callable[[dict[str, Run], list[str], str | None], str]] = {
    "results": _results, "pivot": _pivot, "cost": _cost}


def key_problem(key: str) -> str | None:
    """Why ``key`` cannot be generated (unknown kind, a study file that does not exist), or None."""
    kind, names, _ = parse_key(key)
    if kind not in KINDS:
        return f"unknown kind {kind!r} (known: {', '.join(sorted(KINDS))})"
    if not names:
        return "no study named"
    missing = [n for n in names if not (STUDIES / f"{n}.toml").exists()]
    return f"no studies/{missing[0]}.toml" if missing else None


# --- runs -----------------------------------------------------------------------------------------------------

def study_run(name: str, runs: Path, run: bool) -> pd.DataFrame:
    """The results of ``runs/NAME`` for the current ``studies/NAME.toml`` (run first if ``run``)."""
    return load_run(name, runs, "all" if run else "no").table


def load_run(name: str, runs: Path, run: str = "no") -> Run:
    """``runs/NAME`` of the current ``studies/NAME.toml``; run it first (``run``: "all", or "missing" where it is
    absent or of another version); a `ConfigError` where it is absent or of another version."""
    from hocbf.errors import ConfigError
    from hocbf.study import Study, load_study, read_results
    from hocbf.study.results import read_manifest

    out, path = runs / name, STUDIES / f"{name}.toml"
    config = load_study(path)
    fingerprint = config.fingerprint
    manifest = read_manifest(out)
    current = manifest is not None and manifest.get("fingerprint") == fingerprint
    if run == "all" or (run == "missing" and not current):
        print(f"running {path.relative_to(ROOT)} into {out} ...", flush=True)
        Study.from_file(path).run(out, progress=False)
        manifest = read_manifest(out)
    if manifest is None:
        raise ConfigError(f"no run in {out}: `hocbf run {path.relative_to(ROOT)} --out {out}` (or --run)")
    if manifest.get("fingerprint") != fingerprint:
        raise ConfigError(f"{out} is a run of another version of {path.relative_to(ROOT)} (or of --quick): "
                          "rerun it (--run)")
    table = read_results(out)
    done = set() if table is None else set(table["cell"].astype(str))
    if len(done) < len(config.cells):
        raise ConfigError(f"{out} is unfinished ({len(done)} of {len(config.cells)} cells): "
                          f"`hocbf run {path.relative_to(ROOT)} --out {out} --resume` (or --run)")
    return Run(table, manifest)


def provenance_notes(records: dict[str, dict | None]) -> list[tuple[str, str]]:
    """``(source, difference)`` for each record (a run's or a JSON's ``provenance``, by its source's name) that
    comes from other code or other library versions than this checkout (`hocbf.study.provenance.differences`)."""
    from hocbf.study.provenance import differences, provenance

    here = provenance()
    return [(name, d) for name, record in records.items() for d in differences(record, here)]


def placeholder(names: list[str], runs: Path) -> str:
    """The body of a block whose runs are missing (``--keep`` on an empty block)."""
    commands = ", ".join(f"`hocbf run studies/{n}.toml --out {runs.name}/{n}`" for n in names)
    return f"*Not generated yet: no current run of {', '.join(names)} ({commands}).*\n"


def copy_figures(name: str, runs: Path, text: str, others: tuple[str, ...] = ()) -> list[str]:
    """Copy the figures of ``runs/NAME`` that ``text`` shows as ``img/NAME-FIGURE.png`` to docs/img (not those of
    a longer name among ``others``: ``experiment3-trpo-…`` is that run's, not experiment3's)."""
    from hocbf.study.plots import plot_run

    longer = [o for o in others if o.startswith(f"{name}-")]
    wanted = {m.group("file") for m in IMAGE.finditer(text) if m.group("file").startswith(f"{name}-")
              and not any(m.group("file").startswith(f"{o}-") for o in longer)}
    if not wanted:
        return []
    copied = []
    for fig in plot_run(runs / name, formats=("png",)):
        if f"{name}-{fig.name}" in wanted:
            shutil.copyfile(fig, DOCS / "img" / f"{name}-{fig.name}")
            copied.append(f"{name}-{fig.name}")
    for missing in sorted(wanted - set(copied)):
        print(f"  img/{missing}: runs/{name} draws no such figure (its figures: `hocbf plot {runs / name}`)",
              file=sys.stderr)
    return copied


def results_blocks(keys: list[str], options: Options, text: str = "") -> dict[str, str]:
    """Every ``KIND:NAMES`` key → its table from the runs; the figures ``text`` shows copied to docs/img."""
    from hocbf.errors import ConfigError

    names = list(dict.fromkeys(n for key in keys for n in parse_key(key)[1]))
    runs, failed = {}, {}
    for name in names:
        try:
            runs[name] = load_run(name, options.runs, options.run)
        except ConfigError as exc:
            failed[name] = str(exc)
    if failed and not options.keep:
        raise ConfigError("cannot regenerate:\n  " + "\n  ".join(failed.values()))
    for reason in failed.values():
        print(f"  kept as it is (--keep): {reason}", file=sys.stderr)
    NOTES.extend(provenance_notes({f"runs/{n}": run.manifest.get("provenance") for n, run in runs.items()}))
    bodies = {m.group("key"): m.group("body") for m in BLOCK.finditer(text)}
    blocks = {}
    for key in keys:
        problem = key_problem(key)
        if problem:
            raise ConfigError(f"<!-- generated: {key} -->: {problem}")
        kind, names_, column = parse_key(key)
        if all(n in runs for n in names_) or (kind == "cost" and any(n in runs for n in names_)):
            blocks[key] = KINDS[kind](runs, names_, column)
        elif not bodies.get(key, "").strip():  # --keep: say what is missing rather than show nothing
            blocks[key] = placeholder([n for n in names_ if n not in runs], options.runs)
    if options.figures:
        for name in runs:
            copy_figures(name, options.runs, text, tuple(runs))
    return blocks


# --- pages ----------------------------------------------------------------------------------------------------

#: what the generators found of their sources' provenance (`provenance_notes`), printed by `regenerate` under
#: the page; ``--check`` fails on another library version
NOTES: list[tuple[str, str]] = []

#: page → generator(keys, options, page text) → {key: text}
GENERATORS: dict[str, Callable[[list[str], Options, str], dict[str, str]]] = dict.fromkeys(PAGES, results_blocks)


def fill(text: str, blocks: dict[str, str]) -> str:
    """``text`` with the body of every generated block whose key is in ``blocks`` replaced."""
    return BLOCK.sub(lambda m: m.group(1) + blocks.get(m.group("key"), m.group("body")) + m.group(4), text)


def keys_of(text: str) -> list[str]:
    return [m.group("key") for m in BLOCK.finditer(text)]


def regenerate(pages: list[str], generators: dict[str, Callable], options: Options, check: bool) -> list[str]:
    """Rewrite (or with ``check`` only compare) each page's generated blocks; the pages that were out of date, or
    with ``check`` whose numbers come from other library versions (each said)."""
    stale, versions = [], []
    NOTES.clear()
    for page in pages:
        if page not in generators:
            raise SystemExit(f"{page}: no generator here (pages: {', '.join(sorted(generators))})")
        path = DOCS / page
        text = path.read_text()
        keys = keys_of(text)
        new = fill(text, generators[page](keys, options, text))
        if new != text:
            stale.append(page)
            if not check:
                path.write_text(new)
        state = "out of date" if new != text else "up to date"
        print(f"{page}: {len(keys)} block(s) {state}{'' if check or new == text else ', rewritten'}")
        for source, difference in dict.fromkeys(NOTES):
            said = difference if difference.startswith("no ") else f"computed by {difference}"
            print(f"  {page}: the numbers of {source}: {said}")
            if difference.startswith("another "):
                versions.append(f"{page} ({source}: {difference})")
        NOTES.clear()
    if check and versions:
        print("from other library versions than this checkout's: " + "; ".join(versions) + ": rerun them here, or "
              "install the versions they record")
        stale += [page for page in dict.fromkeys(v.split(" (")[0] for v in versions) if page not in stale]
    return stale


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Regenerate the results tables of the docs pages from the study runs.")
    p.add_argument("pages", nargs="*", default=list(PAGES), help=f"pages under docs/ (default: {' '.join(PAGES)})")
    p.add_argument("--runs", type=Path, default=ROOT / "runs", help="the runs' root folder (default: runs/)")
    p.add_argument("--run", action="store_true", help="run every study first (the long ones take many minutes)")
    p.add_argument("--run-missing", action="store_true", help="run the studies without a current run first")
    p.add_argument("--check", action="store_true", help="only say which page is out of date (exit 1)")
    p.add_argument("--keep", action="store_true", help="leave the blocks of missing or stale runs as they are")
    args = p.parse_args(argv)
    options = Options(runs=args.runs, run="all" if args.run else "missing" if args.run_missing else "no",
                      figures=not args.check, keep=args.keep)
    stale = regenerate(args.pages, GENERATORS, options, args.check)
    if args.check and stale:
        print(f"out of date: {', '.join(stale)}: run `python docs/make_results.py {' '.join(stale)}`")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    from hocbf.errors import ConfigError

    try:
        sys.exit(main())
    except ConfigError as exc:
        sys.exit(f"make_results: {exc}")
