"""Target 5: ``studies/experiment3.toml`` end to end (training included): <= 60 s on 2 cores, <= 2 GB.

Runs the study in a subprocess with ``[solver] fast = false`` (the baseline, autodiff), with ``fast = true``
(the evaluation rollouts on the fast path, as shipped), and with the trainer's exploration filter on the
fast path too (``SafetyFilter(..., fast=True)`` patched into `hocbf.learning.trainer`: what passing the
study's ``fast`` on to the trainer gives). A run that fails (``hocbf run`` exits non-zero) fails the
benchmark. Skipped where the study runner (``hocbf run``) is missing; ``-k "not study"`` leaves these out
(minutes).
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "experiment3.toml"
RUN = """
import functools, json, resource, sys, time
if sys.argv[3] == "1":
    import hocbf.learning.trainer as trainer
    from hocbf.safety_filter import SafetyFilter
    trainer.SafetyFilter = functools.partial(SafetyFilter, fast=True)
from hocbf.cli import main
start = time.perf_counter()
rc = main(["run", sys.argv[1], "--out", sys.argv[2], "--no-progress"])
print(json.dumps({"rc": rc, "wall": time.perf_counter() - start,
                  "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _study(fast: bool, trainer: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        text = re.sub(r"(?m)^fast\s*=.*\n", "", STUDY.read_text())  # the study's own setting, if any, out
        text = text.replace("[solver]\n", f"[solver]\nfast = {'true' if fast else 'false'}\n", 1)
        study = Path(tmp) / "experiment3.toml"
        study.write_text(text)
        proc = subprocess.run([sys.executable, "-c", RUN, str(study), str(Path(tmp) / "out"), str(int(trainer))],
                              capture_output=True, text=True, cwd=ROOT)
        assert proc.returncode == 0, proc.stderr[-2000:]
        facts = json.loads(proc.stdout.strip().splitlines()[-1])
        assert facts["rc"] == 0, f"hocbf run failed: {proc.stderr[-2000:]}"  # a study that does not load is no figure
        return facts


@pytest.mark.parametrize("fast,trainer", [(False, False), (True, False), (True, True)],
                         ids=["autodiff", "fast-eval", "fast-eval+train"])
def test_study_experiment3(benchmark, fast, trainer):
    if not STUDY.exists():
        pytest.skip("studies/experiment3.toml is missing")
    try:
        import hocbf.cli  # noqa: F401
    except ImportError:
        pytest.skip("the study runner (hocbf.cli) is not there yet")
    facts = {}

    def run():
        facts.update(_study(fast, trainer))

    benchmark.group = "5-study-exp3"
    benchmark.extra_info.update({"states": 1, "baseline": not fast, "target": {"max_seconds": 60.0} if fast else None})
    benchmark.pedantic(run, rounds=1, iterations=1)
    benchmark.extra_info.update({"peak_mib": facts.get("peak_mib"), "wall_in_process_s": facts.get("wall"),
                                 "target_peak_mib": 2048})
