"""Regenerate the generated blocks of the docs pages from the study runs, so that a page cannot
contradict the study files:  ``python docs/make_results.py [--run] [--check] [--runs runs]``.

A page holds ``<!-- generated: KEY -->`` … ``<!-- /generated -->`` blocks; `GENERATORS` maps each page to a
function giving the text of each KEY. For ``results.md`` the key ``results:NAME`` is the table of
``runs/NAME`` (written by ``hocbf run studies/NAME.toml``), refused when that run is of another version of
the study file (its fingerprint). Other pages (``performance.md``) register their own generator here.
"""
from __future__ import annotations

import argparse
import re
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
DOCS, STUDIES = ROOT / "docs", ROOT / "studies"
BLOCK = re.compile(r"(<!-- generated: (?P<key>[\w:.-]+) -->\n)(?P<body>.*?)(<!-- /generated -->)", re.S)


def percent(v: float) -> str:
    from hocbf.study.style import percent as fmt

    return fmt(float(v))


def number(v: float) -> str:
    return "-" if pd.isna(v) else f"{v:+.3g}".replace("-", "−")


def results_table(table: pd.DataFrame) -> str:
    """One markdown row per (cell, method): the same numbers, and the same percent format, as ``hocbf run``."""
    lines = ["| cell | method | unsafe / starts | safe rate | safe rate (tol) | goal rate | min h |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for _, r in table.iterrows():
        lines.append(f"| {r['cell']} | {r['method']} | {int(r['unsafe'])} / {int(r['trajectories'])} | "
                     f"{percent(r['safe_rate'])} | {percent(r['safe_rate_tol'])} | {percent(r['goal_rate'])} | "
                     f"{number(r['min_h'])} |")
    return "\n".join(lines) + "\n"


def study_run(name: str, runs: Path, run: bool) -> pd.DataFrame:
    """The results of ``runs/NAME`` for the current ``studies/NAME.toml`` (run first if ``run``)."""
    from hocbf.errors import ConfigError
    from hocbf.study import Study, load_study, read_results
    from hocbf.study.results import read_manifest

    out, path = runs / name, STUDIES / f"{name}.toml"
    if run:
        Study.from_file(path).run(out, progress=False)
    manifest = read_manifest(out)
    if manifest is None:
        raise ConfigError(f"no run in {out}: `hocbf run {path.relative_to(ROOT)} --out {out}` (or --run)")
    if manifest.get("fingerprint") != load_study(path).fingerprint:
        raise ConfigError(f"{out} is a run of another version of {path.relative_to(ROOT)} (or of --quick): "
                          "rerun it (--run)")
    return read_results(out)


def results_blocks(keys: list[str], runs: Path, run: bool) -> dict[str, str]:
    """``results:NAME`` → the table of that study's run; its trajectory and h(t) figures copied to docs/img."""
    from hocbf.study.plots import plot_run

    blocks = {}
    for key in keys:
        kind, _, name = key.partition(":")
        if kind != "results":
            continue
        table = study_run(name, runs, run)
        blocks[key] = results_table(table)
        for fig in plot_run(runs / name, formats=("png",)):
            if fig.name.startswith(("trajectories-", "h-")):
                shutil.copyfile(fig, DOCS / "img" / f"{name}-{fig.name}")
    return blocks


#: page → generator(keys, runs folder, run first?) → {key: text}
GENERATORS: dict[str, Callable[[list[str], Path, bool], dict[str, str]]] = {"results.md": results_blocks}


def fill(text: str, blocks: dict[str, str]) -> str:
    """``text`` with the body of every generated block whose key is in ``blocks`` replaced."""
    return BLOCK.sub(lambda m: m.group(1) + blocks.get(m.group("key"), m.group("body")) + m.group(4), text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Regenerate the generated blocks of docs pages from the study runs.")
    p.add_argument("pages", nargs="*", default=sorted(GENERATORS), help="pages under docs/ (default: all)")
    p.add_argument("--runs", type=Path, default=ROOT / "runs", help="the runs' root folder (default: runs/)")
    p.add_argument("--run", action="store_true", help="run each study first (minutes)")
    p.add_argument("--check", action="store_true", help="only say whether a page is out of date (exit 1)")
    args = p.parse_args(argv)
    stale = []
    for page in args.pages:
        path = DOCS / page
        text = path.read_text()
        keys = [m.group("key") for m in BLOCK.finditer(text)]
        new = fill(text, GENERATORS[page](keys, args.runs, args.run))
        if new != text:
            stale.append(page)
            if not args.check:
                path.write_text(new)
        print(f"{page}: {len(keys)} block(s) {'out of date' if new != text else 'up to date'}"
              f"{'' if args.check or new == text else ', rewritten'}")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
