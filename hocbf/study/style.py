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
    "oracle": {"color": OKABE_ITO["green"], "ls": (0, (1, 1.5)), "marker": "v"},
}
#: rollouts in the trajectory panels: safe, unsafe
SAFE, UNSAFE = OKABE_ITO["blue"], OKABE_ITO["vermillion"]
OBSTACLE, OBSTACLE_EDGE = OKABE_ITO["yellow"], "#8a7a00"
GOAL, START = OKABE_ITO["green"], OKABE_ITO["grey"]
#: the time axis (the study's dt is in the model's time unit)
TIME_LABEL = "time t (model time unit)"

RC = {"font.size": 10, "axes.titlesize": 10, "axes.labelsize": 10, "legend.fontsize": 9, "xtick.labelsize": 9,
      "ytick.labelsize": 9, "figure.dpi": 100, "savefig.dpi": 150, "axes.grid": True, "grid.alpha": 0.25,
      "legend.framealpha": 0.9}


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
    """The axis label of state entry ``index``: the system's ``state_names``/``state_units`` if it has them,
    else ``x_index`` in the system's own unit."""
    names = getattr(system, "state_names", None) or ()
    units = getattr(system, "state_units", None) or ()
    name = names[index] if index < len(names) else f"$x_{{{index}}}$"
    unit = units[index] if index < len(units) else "model unit"
    return f"{name} ({unit})"
