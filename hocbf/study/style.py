"""The figures' shared style: a colour-blind-safe palette (Okabe-Ito), one colour, line style and marker per
method, readable fonts, axis labels with units, and the percent format the tables use."""
from __future__ import annotations

import contextlib
from collections.abc import Iterator

import matplotlib

#: Okabe & Ito (2008), distinguishable under the common colour-vision deficiencies
OKABE_ITO = {"black": "#000000", "orange": "#E69F00", "sky": "#56B4E9", "green": "#009E73", "yellow": "#F0E442",
             "blue": "#0072B2", "vermillion": "#D55E00", "purple": "#CC79A7", "grey": "#999999"}
#: each method's colour, line style and marker, the same in every figure
METHOD_STYLE = {
    "none": {"color": OKABE_ITO["grey"], "ls": ":", "marker": "x"},
    "nominal": {"color": OKABE_ITO["vermillion"], "ls": "-", "marker": "s"},
    "learned": {"color": OKABE_ITO["blue"], "ls": "-", "marker": "o"},
    "learned-nomargin": {"color": OKABE_ITO["sky"], "ls": "--", "marker": "^"},
    "learned-top": {"color": OKABE_ITO["purple"], "ls": "-.", "marker": "D"},
    "oracle": {"color": OKABE_ITO["green"], "ls": (0, (2.5, 1.5)), "marker": "v"},
}
#: rollouts in the trajectory panels: safe, unsafe
SAFE, UNSAFE = OKABE_ITO["blue"], OKABE_ITO["vermillion"]
OBSTACLE, OBSTACLE_EDGE = OKABE_ITO["yellow"], "#8a7a00"
GOAL, START = OKABE_ITO["green"], OKABE_ITO["grey"]
#: the time axis (the study's dt is in the model's time unit; a system's ``time_unit`` names it)
TIME_LABEL = "time t"

RC = {"font.size": 10, "axes.titlesize": 10, "axes.labelsize": 10, "legend.fontsize": 9, "xtick.labelsize": 9,
      "ytick.labelsize": 9, "figure.dpi": 100, "savefig.dpi": 150, "axes.grid": True, "grid.alpha": 0.25,
      "legend.framealpha": 0.9,
      # TrueType (Type 42) fonts in PDF and PS: IEEE PDF eXpress and most publishers refuse Type 3
      "pdf.fonttype": 42, "ps.fonttype": 42}


def method_style(method: str, k: int = 0) -> dict:
    """``color``, ``ls``, ``marker`` of ``method`` (an unknown method cycles through the palette by ``k``)."""
    if method in METHOD_STYLE:
        return dict(METHOD_STYLE[method])
    colors = list(OKABE_ITO.values())
    return {"color": colors[k % len(colors)], "ls": "-", "marker": "o"}


@contextlib.contextmanager
def figure_style() -> Iterator[None]:
    """The shared matplotlib settings for a block."""
    with matplotlib.rc_context(RC):
        yield


def percent(rate: float) -> str:
    """A rate as the tables and the figures print it (``0.85`` → ``"85%"``; NaN → ``"-"``)."""
    return "-" if rate != rate else f"{rate:.0%}"


def state_label(system: object, index: int) -> str:
    """The axis label of state entry ``index``: the system's ``state_labels`` (axis text), else its
    ``state_names``, else ``state i``; with its ``state_units`` entry in brackets where the system gives one."""
    names = getattr(system, "state_labels", None) or getattr(system, "state_names", None) or ()
    units = getattr(system, "state_units", None) or ()
    name = str(names[index]) if index < len(names) else f"state {index}"
    unit = str(units[index]) if index < len(units) and units[index] else ""
    return f"{name} ({unit})" if unit else name


def time_label(system: object) -> str:
    """The time axis' label: ``time t (s)`` where the system gives a ``time_unit``, else ``time t``."""
    unit = getattr(system, "time_unit", None)
    return f"{TIME_LABEL} ({unit})" if unit else TIME_LABEL
