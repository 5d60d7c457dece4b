"""Benchmark set-up: one torch thread, x64 JAX, and every result as a ratio to its group's baseline.

Each benchmark records ``extra_info``: ``states`` (state-steps per call), ``baseline`` (True for the
group's reference), and a ``target`` (``max_us_per_state``, ``min_rate``, ``max_seconds`` or ``max_overhead``:
the benchmark's own ``overhead_vs_bare``, a paired measurement against the group's baseline). The JSON gets, per
benchmark, ``us_per_state``, ``rate`` (state-steps/s), ``speedup`` (baseline median / its median)
and ``target_met``; the terminal shows the same table. ``machine_info`` gets the load average at the start and the
end of the run, torch's version and threads, and the C compiler; the JSON gets the ``provenance`` of the code
(`hocbf.study.provenance`: commit, code hash, library versions). docs/make_performance.py prints them.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys

os.environ.setdefault("JAX_ENABLE_X64", "1")  # cbfpy's recommended CPU settings, before jax is imported
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import torch  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
# 1 thread: on 2 shared cores more threads stall 20-50x; every number here is single-threaded
torch.set_num_threads(1)

_rows: list[dict] = []
_LOAD_START = os.getloadavg()


def _compiler() -> str:
    """The first line of ``$HOCBF_CC --version`` (or cc's, gcc's), or "none"."""
    cc = os.environ.get("HOCBF_CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        return "none"
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return cc
    return out.splitlines()[0] if out else cc


def pytest_benchmark_update_machine_info(config, machine_info):
    """The load average (start and end), torch and the C compiler: what a reader needs to judge the figures."""
    machine_info.update({"load_start": list(_LOAD_START), "load_end": list(os.getloadavg()),
                         "torch": torch.__version__, "torch_threads": torch.get_num_threads(), "cc": _compiler()})


def _summaries(benchmarks) -> list[dict]:
    """Per benchmark: group, name, median, per-state time, rate, speed-up and target."""
    rows = []
    for bench in benchmarks:
        stats = bench.stats if hasattr(bench, "stats") else bench["stats"]
        info = bench.extra_info if hasattr(bench, "extra_info") else bench["extra_info"]
        median = stats.median if hasattr(stats, "median") else stats["median"]
        states = info.get("states", 1)
        rows.append({"group": str(bench.group if hasattr(bench, "group") else bench["group"]),
                     "name": bench.name if hasattr(bench, "name") else bench["name"],
                     "median_s": median, "us_per_state": 1e6 * median / states, "rate": states / median,
                     "baseline": bool(info.get("baseline")), "target": info.get("target"), "info": info})
    by_group: dict[str, float] = {r["group"]: r["median_s"] / r["info"].get("states", 1) for r in rows if r["baseline"]}
    for r in rows:
        base = by_group.get(r["group"])
        r["speedup"] = base / (r["median_s"] / r["info"].get("states", 1)) if base else None
        target = r["target"] or {}
        if "max_us_per_state" in target:
            r["target_met"] = r["us_per_state"] <= target["max_us_per_state"]
        elif "min_rate" in target:
            r["target_met"] = r["rate"] >= target["min_rate"]
        elif "max_seconds" in target:
            r["target_met"] = r["median_s"] <= target["max_seconds"]
        elif "max_overhead" in target:
            r["target_met"] = r["info"].get("overhead_vs_bare", float("inf")) <= target["max_overhead"]
        else:
            r["target_met"] = None
    return rows


def pytest_benchmark_update_json(config, benchmarks, output_json):
    """Add the per-state figures, speed-ups and targets, and the ``provenance`` of the run, to the saved JSON."""
    from hocbf.study.provenance import provenance

    output_json["provenance"] = provenance()  # the code and the library versions (docs/make_performance.py)
    rows = {(r["group"], r["name"]): r for r in _summaries(output_json["benchmarks"])}
    for bench in output_json["benchmarks"]:
        if not os.environ.get("HOCBF_BENCH_KEEP_DATA"):  # every round's timing: megabytes, off by default
            bench["stats"].pop("data", None)
        r = rows[(str(bench["group"]), bench["name"])]
        bench["extra_info"].update({k: r[k] for k in ("us_per_state", "rate", "speedup", "target_met")})


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """A table of every benchmark: per-state time, rate, speed-up over the group's baseline, target."""
    session = getattr(config, "_benchmarksession", None)
    if session is None or not session.benchmarks:
        return
    rows = _summaries(session.benchmarks)
    tr = terminalreporter
    tr.write_sep("=", "hocbf benchmarks: per state, and as a ratio to each group's baseline (B)")
    tr.write_line(f"{'group':<22}{'benchmark':<44}{'us/state':>12}{'state-steps/s':>15}{'speed-up':>10}  target")
    for r in sorted(rows, key=lambda r: (str(r["group"]), -r["rate"])):
        speed = "B" if r["baseline"] else (f"{r['speedup']:.1f}x" if r["speedup"] else "-")
        target = r["target"] or {}
        want = (f"<= {target['max_us_per_state']} us" if "max_us_per_state" in target else
                f">= {target['min_rate']:.0e}/s" if "min_rate" in target else
                f"<= {target['max_seconds']} s" if "max_seconds" in target else
                f"<= +{target['max_overhead']:.0%} (paired)" if "max_overhead" in target else "")
        met = {True: " met", False: " NOT met", None: ""}[r["target_met"]]
        tr.write_line(f"{r['group']:<22}{r['name'][:43]:<44}{r['us_per_state']:>12.3f}{r['rate']:>15.3g}"
                      f"{speed:>10}  {want}{met}")
