"""An OpenGL context for mujoco's offscreen `mujoco.Renderer` without a display: EGL, else OSMesa, each tried in
a child process first (a missing driver can crash the process that opens it)."""
from __future__ import annotations

import functools
import importlib
import os
import subprocess
import sys

from ..errors import HocbfError

#: the headless backends tried, in order, when ``MUJOCO_GL`` is not set
BACKENDS = ("egl", "osmesa")
#: the Debian packages each backend needs
PACKAGES = {"egl": "libegl1 libegl-mesa0 libgl1-mesa-dri", "osmesa": "libosmesa6"}
#: a 16 × 16 render of a sphere: what "the backend works" means
PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="sphere" size="1"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
with mujoco.Renderer(m, 16, 16) as r:
    r.update_scene(d)
    assert r.render().any()
"""


class NoGLError(HocbfError, RuntimeError):
    """No OpenGL backend renders offscreen here (the message says what was tried and what to install)."""


def _probe(backend: str) -> str | None:
    """``None`` if ``backend`` renders in a child process, else the last line of why not."""
    env = {**os.environ, "MUJOCO_GL": backend}
    if backend == "egl" and env.get("PYOPENGL_PLATFORM", "egl") != "egl":
        return f"PYOPENGL_PLATFORM={env['PYOPENGL_PLATFORM']!r} rules EGL out"
    try:
        done = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"{type(exc).__name__}: {exc}"
    if done.returncode == 0:
        return None
    lines = [ln.strip() for ln in (done.stderr or done.stdout).splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit code {done.returncode}"


@functools.cache
def gl_backend() -> str:
    """The backend offscreen rendering uses (``MUJOCO_GL`` if set, else the first of `BACKENDS` that works),
    made mujoco's; `NoGLError` if none works."""
    wanted = os.environ.get("MUJOCO_GL", "").strip().lower()
    tried = []
    for backend in (wanted,) if wanted else BACKENDS:
        why = _probe(backend)
        if why is None:
            _use(backend)
            return backend
        tried.append(f"MUJOCO_GL={backend}: {why}")
    fix = ("; ".join(f"{b}: apt-get install {p}" for b, p in PACKAGES.items()) if not wanted else
           "unset MUJOCO_GL to try " + " and ".join(BACKENDS))
    raise NoGLError(f"no OpenGL for offscreen rendering ({'; '.join(tried)}); {fix}")


def _use(backend: str) -> None:
    """Make ``backend`` the one `mujoco.Renderer` opens (mujoco picks its context class once, at import)."""
    os.environ["MUJOCO_GL"] = backend
    context = sys.modules.get("mujoco.rendering.classic.gl_context")
    if context is not None and getattr(context, "_MUJOCO_GL", backend) != backend and backend in BACKENDS:
        context.GLContext = importlib.import_module(f"mujoco.{backend}").GLContext
