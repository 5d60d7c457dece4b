"""The problems of `peers.py`, each written twice, as its users would: with hocbf and with cbfpy (JAX).

cbfpy's four examples (`cbfpy/examples/*_demo.py`, cbfpy 0.1.0, copied term by term: the point robot in a
box, the point robot and an obstacle, the joint limits, the drone), its adaptive cruise control as a CBF in SI
units (the demo is a CLF-CBF; here the same barrier with a speed-tracking nominal input), and three problems of
the issue's catalogue that cbfpy can state (time-invariant, relative degree 1 or 2): the paper's unicycle, a 3-D
point among 8 spheres in a box, and among 20. A demo's desired state comes from its GUI; here it is fixed, out
of the safe set, so that rows bind. Where a demo puts its obstacle far away (3, 1, 1), it is put inside the box.

``PEERS[name]()`` gives ``(filter, states, cbfpy_step)``: the default hocbf `SafetyFilter`, ``states(B, seed)
→ (x, t)``, and ``cbfpy_step(backend, tol) → (z) → u``, the demo's ``cbf.safety_filter(z, nominal(z))``.
cbfpy's h_2 rows are ``ψ₁ = ḣ + alpha_2(h)``, then ``ψ̇₁ + alpha(ψ₁) >= 0``: the hocbf chain ``c = [c_2, c_1]``
with linear class-K functions; its h_1 rows are ``ḣ + alpha(h) >= 0``.
"""
from __future__ import annotations

import math
import os
from collections.abc import Callable

import torch

import hocbf
from hocbf import HOCBF, Barrier, Controller, SafetyFilter, System

os.environ.setdefault("JAX_ENABLE_X64", "1")
F64 = torch.float64


# --- hocbf: the systems, barriers and nominal controllers as a user writes them ---------------------------

class PointRobot(System):
    """``ṗ = v``, ``v̇ = u / mass`` in 3-D: state ``(p, v)``, force ``u: (3,)``, no input box."""

    state_dim, control_dim = 6, 3
    defaults = {"mass": 1.0}

    def f(self, x, t):
        return torch.cat([x[:, 3:], torch.zeros_like(x[:, 3:])], 1)

    def g(self, x, t):
        g = torch.zeros(x.shape[0], 6, 3, dtype=x.dtype)
        g[:, 3:, :] = torch.eye(3, dtype=x.dtype) / self.mass
        return g


class Drone(System):
    """cbfpy's drone: ``ṗ = u`` (velocity commands), the velocity part of the state has no dynamics."""

    state_dim, control_dim = 6, 3

    def f(self, x, t):
        return torch.zeros_like(x)

    def g(self, x, t):
        return torch.cat([torch.eye(3, dtype=x.dtype), torch.zeros(3, 3, dtype=x.dtype)]).expand(x.shape[0], 6, 3)


class Joints(System):
    """Three joints under velocity control: ``q̇ = u``."""

    state_dim = control_dim = 3

    def f(self, x, t):
        return torch.zeros_like(x)

    def g(self, x, t):
        return torch.eye(3, dtype=x.dtype).expand(x.shape[0], 3, 3)


class Cruise(System):
    """cbfpy's ACC: ``(v_f, v_l, D)``, ``v̇_f = (u − drag(v_f)) / m``, ``Ḋ = v_l − v_f``; ``u`` in newtons."""

    state_dim, control_dim = 3, 1
    defaults = {"mass": 1650.0, "gravity": 9.81, "f0": 0.1, "f1": 5.0, "f2": 0.25}
    control_bounds = ((-0.3 * 1650.0 * 9.81,), (0.3 * 1650.0 * 9.81,))

    def drag(self, v):
        return self.f0 + self.f1 * v + self.f2 * v**2

    def f(self, x, t):
        return torch.stack([-self.drag(x[:, 0]) / self.mass, torch.zeros_like(x[:, 0]), x[:, 1] - x[:, 0]], 1)

    def g(self, x, t):
        g = torch.zeros(x.shape[0], 3, 1, dtype=x.dtype)
        g[:, 0, 0] = 1.0 / self.mass
        return g


class Obstacle(Barrier):
    """cbfpy's obstacle row: the distance minus the closing speed times a look-ahead, minus radii and padding."""

    def __init__(self, z_obs, radii: float = 0.5, padding: float = 0.1, lookahead: float = 2.0) -> None:
        super().__init__()
        self.z_obs, self.radii, self.padding, self.lookahead = torch.tensor(z_obs, dtype=F64), radii, padding, lookahead

    def h(self, x, t):
        d = x[:, :3] - self.z_obs[:3]
        dist = torch.linalg.norm(d, dim=-1)
        closing = ((self.z_obs[3:] - x[:, 3:]) * d).sum(-1) / dist
        return dist - closing * self.lookahead - self.radii - self.padding


class Headway(Barrier):
    """``D − T v_f − ½ (v_l − v_f)² / (c_d g)``."""

    def __init__(self, T: float = 1.8, cd: float = 0.3, gravity: float = 9.81) -> None:
        super().__init__()
        self.T, self.cd, self.gravity = T, cd, gravity

    def h(self, x, t):
        return x[:, 2] - self.T * x[:, 0] - 0.5 * (x[:, 1] - x[:, 0]) ** 2 / (self.cd * self.gravity)


class Sphere(Barrier):
    """``‖p − c‖ − r`` on the position ``x[:, :3]``."""

    def __init__(self, center, radius: float) -> None:
        super().__init__()
        self.center, self.radius = torch.tensor(center, dtype=F64), radius

    def h(self, x, t):
        return torch.linalg.norm(x[:, :3] - self.center, dim=-1) - self.radius


class PD(Controller):
    """``u = Kp (p_des − p) + Kd (v_des − v)`` (``touch``: the point robot demo's target, short by 2r)."""

    def __init__(self, z_des, kp: float = 1.0, kd: float = 1.0, touch: float | None = None) -> None:
        self.z_des, self.kp, self.kd, self.touch = torch.tensor(z_des, dtype=F64), kp, kd, touch

    def __call__(self, x, t):
        target = self.z_des[:3].expand(x.shape[0], 3)
        if self.touch is not None:
            diff = target - x[:, :3]
            target = target - 2 * self.touch * diff / torch.linalg.norm(diff, dim=-1, keepdim=True)
        return self.kp * (target - x[:, :3]) + self.kd * (self.z_des[3:] - x[:, 3:])


class Gain(Controller):
    """``u = k (q_des − q)`` (velocity commands)."""

    def __init__(self, q_des, k: float = 1.0) -> None:
        self.q_des, self.k = torch.tensor(q_des, dtype=F64), k

    def __call__(self, x, t):
        return self.k * (self.q_des - x)


class SpeedTracking(Controller):
    """``u = drag(v_f) + m k (v_des − v_f)`` (newtons)."""

    def __init__(self, system: Cruise, v_des: float = 24.0, k: float = 0.5) -> None:
        self.system, self.v_des, self.k = system, v_des, k

    def __call__(self, x, t):
        v = x[:, 0]
        return (self.system.drag(v) + self.system.mass * self.k * (self.v_des - v))[:, None]


def _uniform(low, high) -> Callable[[int, int], tuple[torch.Tensor, torch.Tensor]]:
    low, high = torch.tensor(low, dtype=F64), torch.tensor(high, dtype=F64)

    def states(n: int, seed: int = 0):
        gen = torch.Generator().manual_seed(seed)
        return low + (high - low) * torch.rand(n, len(low), generator=gen, dtype=F64), torch.zeros(n, dtype=F64)
    return states


def _box(low, high, system: System, c) -> HOCBF:
    box = hocbf.make_barrier("box", position=(0, 1, 2), low=list(low), high=list(high))
    return HOCBF(box, system, c=c)


# --- cbfpy: the same problems in its CBFConfig ------------------------------------------------------------

def _cbfpy(n: int, m: int, f, g, h_1=None, h_2=None, alpha=None, alpha_2=None, u_min=None, u_max=None,
           nominal=None, penalty: dict | None = None, weight: float = 1.0):
    """``(backend, tol) → jitted (z) → u``: a `cbfpy.CBFConfig` of these functions and ``nominal(z)``;
    ``weight`` scales the objective ``‖u − u_des‖²`` (the ACC demo's ``H = 2/m²``: its relaxation penalties are
    then in the units of ``u/m``)."""
    def build(backend: str, tol: float):
        import jax
        import jax.numpy as jnp
        from cbfpy import CBF, CBFConfig

        methods = {"f": lambda self, z: f(jnp, z), "g": lambda self, z: g(jnp, z)}
        if h_1 is not None:
            methods["h_1"] = lambda self, z: h_1(jnp, z)
        if h_2 is not None:
            methods["h_2"] = lambda self, z: h_2(jnp, z)
        if alpha is not None:
            methods["alpha"] = lambda self, h: alpha(jnp, h)
        if alpha_2 is not None:
            methods["alpha_2"] = lambda self, h: alpha_2(jnp, h)
        if weight != 1.0:
            methods["P"] = lambda self, z, u_des: 2 * weight * jnp.eye(m)
            methods["q"] = lambda self, z, u_des: -2 * weight * u_des

        def __init__(self):
            CBFConfig.__init__(self, n=n, m=m, u_min=u_min, u_max=u_max, backend=backend, solver_tol=tol,
                               **(penalty or {}))
        Config = type("Config", (CBFConfig,), {"__init__": __init__, **methods})
        cbf = CBF.from_config(Config())
        return jax.jit(lambda z: cbf.safety_filter(z, nominal(jnp, z)))
    return build


def _obstacle_jax(jnp, z, z_obs, radii=0.5, padding=0.1, lookahead=2.0):
    z_obs = jnp.asarray(z_obs)
    dist = jnp.linalg.norm(z_obs[:3] - z[:3])
    closing = (z_obs[3:] - z[3:]) @ ((z[:3] - z_obs[:3]) / dist)
    return dist - closing * lookahead - radii - padding


# --- the problems -----------------------------------------------------------------------------------------

BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


def point_robot():
    """cbfpy's point_robot_demo: a point mass in the box [-1, 1]³ (h_2, alpha = alpha_2 = h)."""
    s = PointRobot()
    z_des = (1.5, -1.4, 0.8, 0.0, 0.0, 0.0)
    filt = SafetyFilter(s, [_box(*BOX, s, c=[1.0, 1.0])], PD(z_des, touch=0.25))

    def nominal(jnp, z):
        zd = jnp.asarray(z_des)
        diff = zd[:3] - z[:3]
        des = zd[:3] - 2 * 0.25 * diff / jnp.linalg.norm(diff)
        return -(z[:3] - des) - (z[3:] - zd[3:])
    step = _cbfpy(6, 3, lambda jnp, z: jnp.concatenate([z[3:], jnp.zeros(3)]),
                  lambda jnp, z: jnp.vstack([jnp.zeros((3, 3)), jnp.eye(3)]),
                  h_2=lambda jnp, z: jnp.concatenate([jnp.ones(3) - z[:3], z[:3] + jnp.ones(3)]), nominal=nominal)
    return filt, _uniform([-1.0] * 3 + [-1.0] * 3, [1.0] * 3 + [1.0] * 3), step


def point_robot_obstacle():
    """cbfpy's point_robot_obstacle_demo: the box (h_2) and an obstacle row (h_1), alpha = 3h, alpha_2 = h."""
    s = PointRobot()
    z_obs, z_des = (0.3, 0.2, 0.1, -0.1, -0.1, -0.1), (1.5, 1.5, 1.5, 0.0, 0.0, 0.0)
    filt = SafetyFilter(s, [_box(*BOX, s, c=[1.0, 3.0]), HOCBF(Obstacle(z_obs), s, c=3.0)], PD(z_des))
    step = _cbfpy(6, 3, lambda jnp, z: jnp.concatenate([z[3:], jnp.zeros(3)]),
                  lambda jnp, z: jnp.vstack([jnp.zeros((3, 3)), jnp.eye(3)]),
                  h_1=lambda jnp, z: jnp.array([_obstacle_jax(jnp, z, z_obs)]),
                  h_2=lambda jnp, z: jnp.concatenate([jnp.ones(3) - z[:3], z[:3] + jnp.ones(3)]),
                  alpha=lambda jnp, h: 3 * h,
                  nominal=lambda jnp, z: (jnp.asarray(z_des[:3]) - z[:3]) + (jnp.asarray(z_des[3:]) - z[3:]))

    def states(n, seed=0):
        x, t = _uniform([-1.0] * 3 + [-1.0] * 3, [1.0] * 3 + [1.0] * 3)(n, seed)
        far = torch.linalg.norm(x[:, :3] - torch.tensor(z_obs[:3], dtype=F64), dim=-1) > 0.3
        return x[far], t[far]  # the obstacle row is not defined at its centre
    return filt, states, step


def joint_limits():
    """cbfpy's joint_limits_demo: |q_i| <= π/2 − 0.3 under velocity control (h_1, alpha = h)."""
    s = Joints()
    lim = math.pi / 2 - 0.3
    q_des = (2.0, -2.0, 0.5)
    box = hocbf.make_barrier("box", position=(0, 1, 2), low=-lim, high=lim)
    filt = SafetyFilter(s, [HOCBF(box, s, c=1.0)], Gain(q_des))
    step = _cbfpy(3, 3, lambda jnp, z: jnp.zeros(3), lambda jnp, z: jnp.eye(3),
                  h_1=lambda jnp, z: jnp.concatenate([lim - z, z + lim]),
                  nominal=lambda jnp, z: jnp.asarray(q_des) - z)
    return filt, _uniform([-lim] * 3, [lim] * 3), step


def drone():
    """cbfpy's drone_demo: stay in [-2, 2]² × [0.7, 2] and off an obstacle (h_1, alpha = (3, 1, …)·h)."""
    s = Drone()
    z_obs, z_des = (0.5, 0.3, 1.2, -0.1, -0.1, -0.1), (2.5, 2.5, 2.5, 0.0, 0.0, 0.0)
    lo, hi = (-2.0, -2.0, 0.7), (2.0, 2.0, 2.0)
    filt = SafetyFilter(s, [HOCBF(Obstacle(z_obs), s, c=3.0), _box(lo, hi, s, c=1.0)], PD(z_des))
    step = _cbfpy(6, 3, lambda jnp, z: jnp.zeros(6), lambda jnp, z: jnp.vstack([jnp.eye(3), jnp.zeros((3, 3))]),
                  h_1=lambda jnp, z: jnp.concatenate([jnp.array([_obstacle_jax(jnp, z, z_obs)]),
                                                      jnp.asarray(hi) - z[:3], z[:3] - jnp.asarray(lo)]),
                  alpha=lambda jnp, h: jnp.array([3.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]) * h,
                  nominal=lambda jnp, z: (jnp.asarray(z_des[:3]) - z[:3]) + (jnp.asarray(z_des[3:]) - z[3:]),
                  penalty={"cbf_relaxation_penalty": 1e6})

    def states(n, seed=0):
        x, t = _uniform([-2.0, -2.0, 0.7, -1.0, -1.0, -1.0], [2.0, 2.0, 2.0, 1.0, 1.0, 1.0])(n, seed)
        far = torch.linalg.norm(x[:, :3] - torch.tensor(z_obs[:3], dtype=F64), dim=-1) > 0.3
        return x[far], t[far]
    return filt, states, step


def cruise():
    """cbfpy's adaptive cruise control in SI units, as a CBF (alpha = h) with a speed-tracking nominal input."""
    s = Cruise()
    filt = SafetyFilter(s, [HOCBF(Headway(), s, c=1.0)], SpeedTracking(s))
    m, g = 1650.0, 9.81

    def drag(v):
        return 0.1 + 5.0 * v + 0.25 * v**2
    step = _cbfpy(3, 1, lambda jnp, z: jnp.array([-drag(z[0]) / m, 0.0, z[1] - z[0]]),
                  lambda jnp, z: jnp.array([[1.0 / m], [0.0], [0.0]]),
                  h_1=lambda jnp, z: jnp.array([z[2] - 1.8 * z[0] - 0.5 * (z[1] - z[0]) ** 2 / (0.3 * g)]),
                  u_min=[-0.3 * m * g], u_max=[0.3 * m * g],
                  nominal=lambda jnp, z: jnp.array([drag(z[0]) + m * 0.5 * (24.0 - z[0])]),
                  penalty={"cbf_relaxation_penalty": 1e5, "control_relaxation_penalty": 1e6}, weight=1.0 / m**2)
    return filt, _uniform([10.0, 10.0, 40.0], [30.0, 30.0, 120.0]), step


def paper_unicycle():
    """Experiment 1: the unicycle and a circle, ECBF K = [1, 6], |ω| <= 1 (cbfpy: h_2, alpha_2 = c_1 h)."""
    s = hocbf.make_system("unicycle")
    circle = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5)
    ctrl = hocbf.make_controller("go-to-goal", system=s, goal=(2.5, 2.5))
    filt = SafetyFilter(s, [HOCBF.exponential(circle, s, K=[1.0, 6.0])], ctrl)
    c1, c2 = filt.cbfs[0].c
    r, L, u = s.r, s.L, s.u

    def nominal(jnp, z):
        bearing = jnp.arctan2(2.5 - z[1], 2.5 - z[0])
        return jnp.array([L / r * 0.5 * (jnp.remainder(bearing - z[2] + jnp.pi, 2 * jnp.pi) - jnp.pi)])
    step = _cbfpy(3, 1, lambda jnp, z: jnp.array([r * u * jnp.cos(z[2]), r * u * jnp.sin(z[2]), 0.0]),
                  lambda jnp, z: jnp.array([[0.0], [0.0], [r / L]]),
                  h_2=lambda jnp, z: jnp.array([z[0] ** 2 + z[1] ** 2 - 1.5**2]),
                  alpha=lambda jnp, h: c2 * h, alpha_2=lambda jnp, h: c1 * h, u_min=[-1.0], u_max=[1.0],
                  nominal=nominal)

    def states(n, seed=0):
        x, t = _uniform([-3.0, -3.0, -math.pi], [3.0, 3.0, math.pi])(n, seed)
        return x, t
    return filt, states, step


def spheres(count: int):
    """A 3-D point mass (|u_i| <= 2) among ``count`` random spheres of radius 0.3, in the box [-3, 3]³ (ECBF
    K = [1, 3] on every row), driven by ``2 tanh(goal − p)``."""
    def build():
        s = PointRobot(control_bounds=((-2.0,) * 3, (2.0,) * 3))
        gen = torch.Generator().manual_seed(1)
        centers = (torch.rand(count, 3, generator=gen, dtype=F64) * 4 - 2).tolist()
        box = hocbf.make_barrier("box", position=(0, 1, 2), low=-3.0, high=3.0)
        cbfs = [HOCBF.exponential(Sphere(c, 0.3), s, K=[1.0, 3.0]) for c in centers]
        cbfs.append(HOCBF.exponential(box, s, K=[1.0, 3.0]))
        goal = torch.tensor([2.5, 2.5, 2.5], dtype=F64)
        filt = SafetyFilter(s, cbfs, lambda x, t: 2.0 * torch.tanh(goal - x[:, :3]))
        c1, c2 = filt.cbfs[0].c

        def h_2(jnp, z):
            d = jnp.linalg.norm(z[:3][None, :] - jnp.asarray(centers), axis=1) - 0.3
            return jnp.concatenate([d, z[:3] + 3.0, 3.0 - z[:3]])
        step = _cbfpy(6, 3, lambda jnp, z: jnp.concatenate([z[3:], jnp.zeros(3)]),
                      lambda jnp, z: jnp.vstack([jnp.zeros((3, 3)), jnp.eye(3)]), h_2=h_2,
                      alpha=lambda jnp, h: c2 * h, alpha_2=lambda jnp, h: c1 * h, u_min=[-2.0] * 3, u_max=[2.0] * 3,
                      nominal=lambda jnp, z: 2.0 * jnp.tanh(jnp.array([2.5, 2.5, 2.5]) - z[:3]))

        def states(n, seed=0):
            x, t = _uniform([-2.5] * 3 + [-1.0] * 3, [2.5] * 3 + [1.0] * 3)(n, seed)
            far = (torch.cdist(x[:, :3], torch.tensor(centers, dtype=F64)) > 0.05).all(1)
            return x[far], t[far]
        return filt, states, step
    return build


#: name → builder of ``(hocbf filter, states, cbfpy step builder)``
PEERS: dict[str, Callable] = {
    "cbfpy point robot (box)": point_robot,
    "cbfpy point robot + obstacle": point_robot_obstacle,
    "cbfpy joint limits": joint_limits,
    "cbfpy drone": drone,
    "cbfpy ACC, SI units": cruise,
    "paper unicycle": paper_unicycle,
    "3-D point, 8 spheres + box": spheres(8),
    "3-D point, 20 spheres + box": spheres(20),
}
