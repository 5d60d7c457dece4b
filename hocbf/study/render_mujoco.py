"""MuJoCo frames of recorded states: the plant's model posed at each stored state and drawn offscreen, a top-down
map of the plotted window (the path so far, the goal) with a close-up of the robot in its emptiest corner."""
from __future__ import annotations

from typing import Any

import matplotlib.colors
import numpy as np

from . import style as st
from .config import StudyConfig
from .render_gl import NoGLError, gl_backend

#: the close-up's share of the panel's side, its distance to the robot and its camera's elevation (degrees)
INSET, CLOSE, TILT = 0.36, 0.7, -65.0
#: the drawn path: at most this many segments, this wide
TRAIL, WIDTH = 300, 0.03


def _rgba(color: str, alpha: float = 1.0) -> np.ndarray:
    return np.array(matplotlib.colors.to_rgba(color, alpha), dtype=np.float32)


class MujocoFrames:
    """``frame(x_so_far (k+1, 3), t, method)`` → ``(size, size, 3)``: ``plant.posed`` at ``x_so_far[-1]``."""

    def __init__(self, plant: Any, config: StudyConfig, rolls: list, xlim: tuple, ylim: tuple, size: int) -> None:
        backend = gl_backend()  # NoGLError: says what was tried
        self.mj, self.plant, self.config = plant.mujoco, plant, config
        mj, model = self.mj, plant.mj_model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        try:
            self.map = mj.Renderer(model, size, size, max_geom=4 * TRAIL)
            self.zoom = mj.Renderer(model, int(size * INSET), int(size * INSET), max_geom=4 * TRAIL)
        except Exception as exc:  # a backend the probe passed but this process cannot open (imported before)
            raise NoGLError(f"mujoco.Renderer (MUJOCO_GL={backend}) fails: {type(exc).__name__}: {exc}; set "
                            f"MUJOCO_GL={backend} before Python starts") from exc
        self.data, self.size = mj.MjData(model), size
        model.vis.headlight.ambient[:] = 0.35  # no lights in the model: a brighter headlight, no dark corners
        model.vis.headlight.diffuse[:] = 0.45
        self.body = mj.mj_name2id(model, mj.mjtObj.mjOBJ_GEOM, "body")
        for g in range(model.ngeom):  # the obstacles in the figures' colour
            if model.body_mocapid[model.geom_bodyid[g]] >= 0:
                model.geom_rgba[g] = _rgba(st.OBSTACLE, 0.9)
        self.camera = mj.MjvCamera()
        cx, cy = 0.5 * (xlim[0] + xlim[1]), 0.5 * (ylim[0] + ylim[1])
        half = 0.5 * max(xlim[1] - xlim[0], ylim[1] - ylim[0])
        fovy = np.deg2rad(model.vis.global_.fovy)
        self.camera.lookat[:] = (cx, cy, 0.0)
        self.camera.distance, self.camera.azimuth, self.camera.elevation = half / np.tan(fovy / 2), 90.0, -90.0
        self.close = mj.MjvCamera()
        self.close.distance, self.close.azimuth, self.close.elevation = CLOSE, 90.0, TILT
        self.halo = 0.035 * 2 * half  # the robot's marker on the map: a disc 3.5% of the window across
        # per method, fixed over its frames: the close-up never hides that method's robot or path
        self.corner = {r.method: _emptiest_corner(r.x[: r.steps + 1, :2], config, (cx, cy)) for r in rolls}

    def __call__(self, x: np.ndarray, t: float, method: str) -> np.ndarray:
        mj, model = self.mj, self.plant.mj_model
        self.plant.posed(x[-1], t, self.data)
        model.geom_rgba[self.body] = _rgba(st.method_style(method)["color"])
        self.map.update_scene(self.data, camera=self.camera)
        self._decorate(self.map.scene, x, method)
        self._halo(self.map.scene, x[-1], method)
        image = self.map.render().copy()
        self.close.lookat[:] = (x[-1, 0], x[-1, 1], 0.0)
        self.zoom.update_scene(self.data, camera=self.close)
        self._decorate(self.zoom.scene, x, method)
        inset = self.zoom.render()
        s, n = inset.shape[0], self.size
        side, height = self.corner[method]
        r0 = 0 if height == "top" else n - s
        c0 = 0 if side == "left" else n - s
        image[r0:r0 + s, c0:c0 + s] = 40  # a dark frame around the close-up
        image[r0 + 2:r0 + s - 2, c0 + 2:c0 + s - 2] = inset[2:-2, 2:-2]
        return image

    def _halo(self, scene: Any, x: np.ndarray, method: str) -> None:
        """A translucent disc under the robot, so that it is found on the map at once."""
        if scene.ngeom < scene.maxgeom:
            self.mj.mjv_initGeom(scene.geoms[scene.ngeom], self.mj.mjtGeom.mjGEOM_CYLINDER,
                                 np.array([self.halo, 0.001, 0.0]), np.array([x[0], x[1], 0.003]), np.eye(3).ravel(),
                                 _rgba(st.method_style(method)["color"], 0.35))
            scene.ngeom += 1

    def _decorate(self, scene: Any, x: np.ndarray, method: str) -> None:
        """The goal square and the path so far, added to the scene's geoms."""
        mj = self.mj
        goal = self.config.goal
        if goal is not None and scene.ngeom < scene.maxgeom:
            c, w = goal.center, goal.half_width
            mj.mjv_initGeom(scene.geoms[scene.ngeom], mj.mjtGeom.mjGEOM_BOX, np.array([w, w, 0.002]),
                            np.array([c[0], c[1], 0.002]), np.eye(3).ravel(), _rgba(st.GOAL, 0.45))
            scene.ngeom += 1
        pts = x[np.unique(np.linspace(0, len(x) - 1, min(len(x), TRAIL + 1)).round().astype(int)), :2]
        color = _rgba(st.method_style(method)["color"], 0.9)
        for a, b in zip(pts[:-1], pts[1:]):
            if scene.ngeom >= scene.maxgeom or np.allclose(a, b):
                continue
            g = scene.geoms[scene.ngeom]
            mj.mjv_initGeom(g, mj.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.eye(3).ravel(), color)
            mj.mjv_connector(g, mj.mjtGeom.mjGEOM_CAPSULE, WIDTH, np.array([a[0], a[1], 0.004]),
                             np.array([b[0], b[1], 0.004]))
            scene.ngeom += 1


def _emptiest_corner(pts: np.ndarray, config: StudyConfig, centre: tuple) -> tuple[str, str]:
    """The quadrant of the window (left/right, bottom/top) with the fewest of the path's points ``(T, 2)`` and
    no goal."""
    if config.goal is not None:
        pts = np.concatenate([pts, np.repeat(np.asarray(config.goal.center, dtype=float)[None, :2], len(pts) + 1, 0)])
    best = min(((sx, sy) for sy in ("bottom", "top") for sx in ("right", "left")),
               key=lambda q: int(np.sum(((pts[:, 0] > centre[0]) == (q[0] == "right")) &
                                        ((pts[:, 1] > centre[1]) == (q[1] == "top")))))
    return best
