"""``mujoco-unicycle``: the paper's differential-drive robot as a MuJoCo rigid-body simulation (a `Plant`).

A chassis (a box with mass and inertia) on two velocity-controlled wheels of radius ``r`` an axle ``L`` apart
(actuator gain ``kv``, torques limited to ``torque``), a frictionless caster, and ground friction ``friction``
that lets the wheels slip. The input ``ω`` sets the wheel speeds as in the paper's model (eq. (14)):
``θ̇ = (r/L)(u_l − u_r)`` with ``u = (u_l + u_r)/2``, ``ω = u_l − u_r``, so ``u_l = u + ω/2``, ``u_r = u − ω/2``.
The paper's ``u_l`` turns the robot counterclockwise when faster, so its wheel sits at body ``y = −L/2``.
The measured ``(x, y, θ)`` is the chassis pose read from the simulation (``θ`` unwrapped). Every start is one
world of a batch stepped by ``mujoco.rollout``. Obstacles are mocap bodies (drawn, not collided with).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from hocbf.errors import ConfigError
from hocbf.plant import Plant

#: where the engine's clock starts: an unstable world is reset to the model's start with its clock at 0, so a clock
#: that never starts at 0 shows every reset, the first engine step's included (the dynamics do not read it)
CLOCK = 1000.0

#: how a missing engine is reported
EXTRA = 'the mujoco-unicycle plant needs MuJoCo: pip install "hocbf[mujoco]"'


def _mujoco() -> Any:
    try:
        import mujoco
        from mujoco import rollout  # noqa: F401 - the batched stepping
    except ImportError as exc:
        raise ConfigError(f"{EXTRA} ({exc})") from None
    except RuntimeError as exc:  # mujoco refuses to import with a bad MUJOCO_GL
        raise ConfigError(f"mujoco does not import: {exc}") from None
    return mujoco


def robot_xml(r: float, L: float, mass: float, kv: float, torque: float, friction: float, timestep: float,
              obstacles: Sequence[dict[str, Any]]) -> str:
    """The MJCF of the robot on a plane, with one mocap cylinder per obstacle."""
    hw = 0.01  # half the wheel width
    cx, cy, cz = 0.8 * r, max(0.25 * L, 0.01), 0.3 * r  # chassis half-sizes; its centre ahead of the axle
    caster = 0.2 * r
    # a sphere touches the ground at one point below the hub (a flat cylinder would scrub when turning); the
    # cylinder is drawn only
    wheel = (f'<geom type="sphere" size="{r}" mass="{0.05 * mass}" rgba="0 0 0 0"/>'
             f'<geom type="cylinder" size="{r} {hw}" euler="90 0 0" contype="0" conaffinity="0" mass="0" '
             'rgba="0.1 0.1 0.1 1"/>')
    mocap = "".join(
        f'<body name="obstacle{i}" mocap="true" pos="{o["center"][0]} {o["center"][1]} 0.05">'
        f'<geom type="cylinder" size="{o["radius"]} 0.05" rgba="0.8 0.2 0.2 0.5" contype="0" conaffinity="0"/>'
        f'</body>' for i, o in enumerate(obstacles))
    return f"""
<mujoco model="differential-drive">
  <option timestep="{timestep}" integrator="implicitfast"/>
  <default><geom friction="{friction} 0.005 0.0001"/></default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" rgba="0.9 0.9 0.9 1"/>
    <body name="chassis" pos="0 0 {r}">
      <freejoint name="root"/>
      <geom name="body" type="box" pos="{0.5 * cx} 0 0" size="{cx} {cy} {cz}" mass="{mass}" rgba="0.2 0.4 0.8 1"/>
      <geom name="caster" type="sphere" pos="{1.5 * cx} 0 {-r + caster}" size="{caster}" mass="0.01"
            condim="1" priority="1" friction="0 0 0"/>
      <body name="wheel_l" pos="0 {-L / 2} 0">
        <joint name="wheel_l" type="hinge" axis="0 1 0" damping="0"/>
        {wheel}
      </body>
      <body name="wheel_r" pos="0 {L / 2} 0">
        <joint name="wheel_r" type="hinge" axis="0 1 0" damping="0"/>
        {wheel}
      </body>
    </body>
    {mocap}
  </worldbody>
  <actuator>
    <velocity name="u_l" joint="wheel_l" kv="{kv}" forcelimited="true" forcerange="{-torque} {torque}"/>
    <velocity name="u_r" joint="wheel_r" kv="{kv}" forcelimited="true" forcerange="{-torque} {torque}"/>
  </actuator>
</mujoco>"""


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


class MujocoUnicycle(Plant):
    """A batch of MuJoCo differential-drive robots; state ``(x, y, θ)``, input ``ω`` (``u`` held as a parameter).

    Args:
        r, L, u: wheel radius, axle length and mean wheel speed (the unicycle's parameters).
        mass: chassis mass (its inertia is the box's); kv: wheel velocity gain (N·m·s/rad); torque: wheel torque
            limit (N·m); friction: wheel-ground sliding friction; timestep: the engine's step (s; each held
            ``dt`` is split into whole engine steps); obstacles: ``[{center, radius, velocity}]`` mocap bodies.
    """

    state_dim = 3
    control_dim = 1

    def __init__(self, r: float = 0.1, L: float = 0.1, u: float = 1.0, mass: float = 1.0, kv: float = 0.5,
                 torque: float = 1.0, friction: float = 1.0, timestep: float = 0.01,
                 obstacles: Sequence[dict[str, Any]] = (), seed: int = 0) -> None:
        self.mujoco = _mujoco()
        values = {"r": r, "L": L, "mass": mass, "kv": kv, "torque": torque, "friction": friction,
                  "timestep": timestep}
        for name, value in values.items():
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"mujoco-unicycle parameter {name} must be a number > 0, got {value!r}")
        if not isinstance(u, (int, float)) or not math.isfinite(u):
            raise ConfigError(f"mujoco-unicycle parameter u must be a finite number, got {u!r}")
        self.obstacles = [self._obstacle(i, o) for i, o in enumerate(obstacles)]
        self.r, self.L, self.u, self.timestep, self.seed = float(r), float(L), float(u), float(timestep), seed
        self.torque = float(torque)
        self.xml = robot_xml(r, L, mass, kv, torque, friction, timestep, self.obstacles)
        self.model_ = self.mujoco.MjModel.from_xml_string(self.xml)
        self.data = self.mujoco.MjData(self.model_)
        m = self.mujoco
        self._spec = m.mjtState.mjSTATE_FULLPHYSICS
        self._nstate = m.mj_stateSize(self.model_, self._spec)
        self._qpos = m.mj_stateSize(self.model_, m.mjtState.mjSTATE_TIME)
        self._qvel = self._qpos + self.model_.nq
        self._state: np.ndarray | None = None

    @staticmethod
    def _obstacle(i: int, spec: dict[str, Any]) -> dict[str, Any]:
        rule = (f"mujoco-unicycle obstacles[{i}] must be {{center = [x, y], radius = R > 0, velocity = [vx, vy] "
                f"(optional)}} of finite numbers")
        try:
            out = {"center": [float(v) for v in spec["center"]], "radius": float(spec["radius"]),
                   "velocity": [float(v) for v in spec.get("velocity", (0.0, 0.0))]}
        except (KeyError, TypeError, ValueError, AttributeError):
            raise ConfigError(f"{rule}, got {spec!r}") from None
        for key in ("center", "velocity"):
            if len(out[key]) != 2:  # a third number (a height?) was cut off, silently, before
                raise ConfigError(f"{rule}: {key} has {len(out[key])} number(s), got {spec[key]!r} (the plane is 2-D)")
        if not all(math.isfinite(v) for v in (*out["center"], *out["velocity"], out["radius"])) or out["radius"] <= 0:
            raise ConfigError(f"{rule}, got {spec!r}")
        return out

    def reset(self, x0: Tensor, t0: float = 0.0) -> Tensor:
        """Robots at ``x0: (B, 3)``, rolling at the mean wheel speed ``u``; the first measurement ``(B, 3)``."""
        m, data = self.mujoco, self.data
        B = x0.shape[0]
        x = x0.detach().double().cpu().numpy()
        m.mj_resetData(self.model_, data)
        template = np.empty(self._nstate)
        m.mj_getState(self.model_, data, template, self._spec)
        state = np.tile(template, (B, 1))
        q, v = self._qpos, self._qvel
        state[:, 0] = CLOCK  # the engine's clock, for telling its resets only (self._t is the time)
        state[:, q], state[:, q + 1] = x[:, 0], x[:, 1]
        state[:, q + 3:q + 7] = np.stack([np.cos(x[:, 2] / 2), 0 * x[:, 2], 0 * x[:, 2], np.sin(x[:, 2] / 2)], 1)
        speed = self.r * self.u
        state[:, v], state[:, v + 1] = speed * np.cos(x[:, 2]), speed * np.sin(x[:, 2])
        state[:, v + 6], state[:, v + 7] = self.u, self.u  # both wheels spin at u
        self._state, self._theta, self._dtype = state, x[:, 2].copy(), x0.dtype
        self._lost = np.zeros(B, dtype=bool)
        self._t = torch.full((B,), float(t0), dtype=x0.dtype)
        return self.state

    def wheel_speeds(self, omega: np.ndarray) -> np.ndarray:
        """The wheel speed targets ``(B, 2)`` = ``(u_l, u_r) = (u + ω/2, u − ω/2)`` for ``ω: (B,)``."""
        return np.stack([self.u + 0.5 * omega, self.u - 0.5 * omega], 1)

    def step(self, u: Tensor, dt: float) -> Tensor:
        """Hold ``ω = u: (B, 1)`` for ``dt`` (whole engine steps); ``(B, 3)``, NaN rows where the engine failed."""
        from mujoco import rollout

        n = max(1, round(dt / self.timestep))
        ctrl = self.wheel_speeds(u.detach().double().cpu().numpy()[:, 0])[:, None, :]
        expected = self._state[:, 0] + n * self.timestep
        states, _ = rollout.rollout(self.model_, self.data, self._state, ctrl, nstep=n)
        self._state = np.ascontiguousarray(states[:, -1])
        # mj_step resets an unstable world (NaN or huge position, velocity, acceleration: its warnings) to the
        # model's start, its clock to 0, then steps on: the clock, which starts at CLOCK, never at 0, shows every
        # reset (rollout leaves in data.warning the counts of its last world only, so they cannot tell which)
        reset = np.abs(self._state[:, 0] - expected) > 0.5 * self.timestep
        self._lost |= reset | ~np.isfinite(self._state).all(1)
        self._t = self._t + dt
        return self.state

    @property
    def state(self) -> Tensor:
        """``(B, 3)``: chassis ``(x, y)`` and its yaw, unwrapped against the last one; NaN for a lost robot."""
        s, q = self._state, self._qpos
        w, z = s[:, q + 3], s[:, q + 6]
        qx, qy = s[:, q + 4], s[:, q + 5]
        yaw = np.arctan2(2 * (w * z + qx * qy), 1 - 2 * (qy * qy + z * z))
        self._theta = self._theta + _wrap(yaw - self._theta)
        out = np.stack([s[:, q], s[:, q + 1], self._theta], 1)
        out[self._lost] = np.nan
        return torch.as_tensor(out, dtype=self._dtype)

    @property
    def t(self) -> Tensor:
        return self._t

    def disturb(self, dx: Tensor) -> None:
        """Shift the chassis by ``dx: (B, 3)`` (position and yaw; its velocity turns with it)."""
        d = dx.detach().double().cpu().numpy()
        s, q, v = self._state, self._qpos, self._qvel
        s[:, q] += d[:, 0]
        s[:, q + 1] += d[:, 1]
        half = d[:, 2] / 2
        cw, sw = np.cos(half), np.sin(half)  # left-multiply by a yaw rotation
        w, x, y, z = (s[:, q + 3 + i].copy() for i in range(4))
        s[:, q + 3], s[:, q + 4], s[:, q + 5], s[:, q + 6] = (cw * w - sw * z, cw * x - sw * y, cw * y + sw * x,
                                                              cw * z + sw * w)
        vx, vy = s[:, v].copy(), s[:, v + 1].copy()
        c, sn = np.cos(d[:, 2]), np.sin(d[:, 2])
        s[:, v], s[:, v + 1] = c * vx - sn * vy, sn * vx + c * vy

    def obstacle_centers(self, t: float) -> list[tuple[float, float]]:
        """Where the mocap obstacles are at time ``t``."""
        return [(o["center"][0] + o["velocity"][0] * t, o["center"][1] + o["velocity"][1] * t)
                for o in self.obstacles]

    def scene(self, i: int) -> Any:
        """An ``MjData`` of robot ``i`` now, the obstacles' mocap bodies moved to this time (for rendering)."""
        m, data = self.mujoco, self.mujoco.MjData(self.model_)
        m.mj_setState(self.model_, data, self._state[i], self._spec)
        return self._at(data, float(self._t[i]))

    @property
    def mj_model(self) -> Any:
        """The ``MjModel`` of one robot and the obstacles (what `hocbf render` draws)."""
        return self.model_

    def posed(self, x: Sequence[float], t: float, data: Any = None) -> Any:
        """``data`` (a new ``MjData`` if ``None``) with the chassis at the recorded pose ``x = (x, y, θ)``, its
        wheels on the ground, and the obstacles at time ``t``: a replay of a stored state, not a simulation."""
        data = self.mujoco.MjData(self.model_) if data is None else data
        half = 0.5 * float(x[2])
        data.qpos[:7] = (float(x[0]), float(x[1]), self.r, math.cos(half), 0.0, 0.0, math.sin(half))
        return self._at(data, t)

    def _at(self, data: Any, t: float) -> Any:
        """``data`` with the mocap obstacles moved to time ``t``, its derived quantities computed."""
        for k, (cx, cy) in enumerate(self.obstacle_centers(t)):
            data.mocap_pos[k, :2] = (cx, cy)
        self.mujoco.mj_forward(self.model_, data)
        return data
