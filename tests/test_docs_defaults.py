"""The defaults the docs state are the code's: the QP's infeasibility policy (quickstart, studies, math) and the
constants of the least-violation and slack policies written out in docs/math.md."""
from __future__ import annotations

import inspect
import math
import re
from pathlib import Path

from hocbf import qp
from hocbf.study.schema import SolverSpec

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _power(text: str, symbol: str) -> float:
    """The value of ``symbol = 10^{k}`` in ``text`` (LaTeX)."""
    found = re.search(re.escape(symbol) + r"\s*=\s*10\^\{(-?\d+)\}", text)
    assert found, f"{symbol} = 10^{{k}} is not in the text"
    return 10.0 ** int(found.group(1))


def test_the_documented_default_policy_is_the_code_s():
    default = inspect.signature(qp.QPBackend.__init__).parameters["policy"].default
    quick = (DOCS / "quickstart.md").read_text()
    said = re.findall(r'`policy="([\w-]+)"`, the default', quick)
    assert said == [default], said
    assert not re.search(r'`policy="(?!%s)[\w-]+"`,? \(?default' % re.escape(default), quick)
    studies = (DOCS / "studies.md").read_text()
    row = next(line for line in studies.splitlines() if line.startswith("| `[solver] policy`"))
    assert row.split("|")[3].strip() == f'`"{SolverSpec().policy}"`' == f'`"{default}"`'
    assert "**`least-violation` (the default)**" in (DOCS / "math.md").read_text()


def test_math_md_states_the_least_violation_constants_of_the_code():
    text = (DOCS / "math.md").read_text()
    assert math.isclose(_power(text, r"\varepsilon"), qp.LV_EPS)
    assert math.isclose(_power(text, r"\tau"), qp.STAGE2_TOL)
    weight = inspect.signature(qp.QPBackend.__init__).parameters["slack_weight"].default
    assert "`slack_weight`, default $\\rho = 10^{" in text
    assert math.isclose(_power(text, r"\rho"), weight)
    steps = {1: "one proximal step"}[qp.REFINE_STEPS]
    assert steps in text


def test_the_readme_names_every_entry_point_group():
    from hocbf.registry import GROUPS

    readme = (DOCS.parent / "README.md").read_text()
    para = readme[readme.index("through entry points (groups"):][:400]
    named = re.findall(r"`hocbf\.(\w+)`", para.split(":")[0])
    assert named == list(GROUPS)
