"""User-style systems and barriers (issue 23): each entry builds a default `SafetyFilter` as a user writes it.

The entries use what users write: rotation matrices built with ``torch.stack`` and ``@``, a mass matrix
inverted by ``torch.linalg.solve``, SI units (newtons), boolean-mask assignment, ``torch.where``,
``logsumexp``, in-place writes into fresh buffers (in ``f``, ``g`` and ``h``), ``torch.linalg.norm``,
``torch.linalg.cross``, ``inv``, ``det``. `CATALOGUE` maps a name to a builder of ``(filter, states)``;
``states(n, seed)`` samples ``(x, t)`` where the problem is defined. `tests/test_catalogue.py` checks them.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

import hocbf
from hocbf import HOCBF, Barrier, Controller, SafetyFilter, System

F64 = torch.float64
K2 = [1.0, 3.0]


# --- controllers ------------------------------------------------------------------------------------

class Toward(Controller):
    """``u = clip(gain · (target − x[:, :m]))``-like smooth nominal input: ``scale · tanh(target − x[:, idx])``."""

    def __init__(self, index, target, scale=1.0, offset=None):
        self.index, self.target, self.scale = list(index), torch.tensor(target, dtype=F64), scale
        self.offset = None if offset is None else torch.tensor(offset, dtype=F64)

    def __call__(self, x, t):
        u = self.scale * torch.tanh(self.target.to(x.dtype) - x[:, self.index])
        return u if self.offset is None else u + self.offset.to(x.dtype)


# --- systems ----------------------------------------------------------------------------------------

class PlanarQuadrotor(System):
    """``(px, pz, θ, vx, vz, ω)``, ``u = (T1, T2)`` rotor thrusts (N); the body axis by a 2×2 rotation."""

    state_dim, control_dim = 6, 2
    defaults = {"mass": 0.5, "inertia": 0.01, "arm": 0.15, "gravity": 9.81}
    control_bounds = ((0.0, 0.0), (6.0, 6.0))

    def f(self, x, t):
        out = torch.zeros_like(x)
        out[:, 0:3] = x[:, 3:6]
        out[:, 4] = -self.gravity
        return out

    def g(self, x, t):
        th = x[:, 2]
        R = torch.stack([torch.stack([torch.cos(th), -torch.sin(th)], -1),
                         torch.stack([torch.sin(th), torch.cos(th)], -1)], -2)  # (B, 2, 2)
        body = torch.tensor([0.0, 1.0], dtype=x.dtype)
        thrust_dir = (R @ body) / self.mass  # (B, 2)
        G = x.new_zeros(x.shape[0], 6, 2)
        G[:, 3:5, 0] = thrust_dir
        G[:, 3:5, 1] = thrust_dir
        G[:, 5, 0] = -self.arm / self.inertia
        G[:, 5, 1] = self.arm / self.inertia
        return G


def _rotation(phi: Tensor, theta: Tensor, psi: Tensor) -> Tensor:
    """``R = Rz(ψ) Ry(θ) Rx(φ)``, ``(B, 3, 3)``."""
    one, zero = torch.ones_like(phi), torch.zeros_like(phi)
    c, s = torch.cos, torch.sin
    Rx = torch.stack([one, zero, zero, zero, c(phi), -s(phi), zero, s(phi), c(phi)], -1).reshape(-1, 3, 3)
    Ry = torch.stack([c(theta), zero, s(theta), zero, one, zero, -s(theta), zero, c(theta)], -1).reshape(-1, 3, 3)
    Rz = torch.stack([c(psi), -s(psi), zero, s(psi), c(psi), zero, zero, zero, one], -1).reshape(-1, 3, 3)
    return Rz @ Ry @ Rx


class Quadrotor3D(System):
    """``(p (3), v (3), φ, θ, ψ)``, ``u = (T, φ̇, θ̇, ψ̇)``: ``v̇ = R(φ, θ, ψ) e₃ T / mass − g e₃``."""

    state_dim, control_dim = 9, 4
    defaults = {"mass": 1.0, "gravity": 9.81}
    control_bounds = ((0.0, -2.0, -2.0, -2.0), (20.0, 2.0, 2.0, 2.0))

    def f(self, x, t):
        out = torch.zeros_like(x)
        out[:, :3] = x[:, 3:6]
        out[:, 5] = -self.gravity
        return out

    def g(self, x, t):
        R = _rotation(x[:, 6], x[:, 7], x[:, 8])
        e3 = torch.tensor([0.0, 0.0, 1.0], dtype=x.dtype)
        G = x.new_zeros(x.shape[0], 9, 4)
        G[:, 3:6, 0] = (R @ e3) / self.mass
        G[:, 6:9, 1:4] = torch.eye(3, dtype=x.dtype)
        return G


class TwoLinkArm(System):
    """``(q1, q2, q̇1, q̇2)``, ``u`` = joint torques (N·m): ``q̈ = M(q)⁻¹ (u − C(q, q̇) q̇ − G(q))``."""

    state_dim, control_dim = 4, 2
    defaults = {"m1": 1.0, "m2": 1.0, "l1": 1.0, "l2": 1.0, "gravity": 9.81}
    control_bounds = ((-30.0, -30.0), (30.0, 30.0))

    def mass_matrix(self, q2: Tensor) -> Tensor:
        m1, m2, l1, l2 = self.m1, self.m2, self.l1, self.l2
        a = (m1 + m2) * l1 ** 2 + m2 * l2 ** 2 + 2 * m2 * l1 * l2 * torch.cos(q2)
        b = m2 * l2 ** 2 + m2 * l1 * l2 * torch.cos(q2)
        d = torch.full_like(q2, m2 * l2 ** 2)
        return torch.stack([torch.stack([a, b], -1), torch.stack([b, d], -1)], -2)

    def bias(self, x: Tensor) -> Tensor:
        q1, q2, dq1, dq2 = x.unbind(-1)
        m1, m2, l1, l2, g0 = self.m1, self.m2, self.l1, self.l2, self.gravity
        hh = m2 * l1 * l2 * torch.sin(q2)
        coriolis = torch.stack([-hh * (2 * dq1 * dq2 + dq2 ** 2), hh * dq1 ** 2], -1)
        gravity = torch.stack([(m1 + m2) * g0 * l1 * torch.cos(q1) + m2 * g0 * l2 * torch.cos(q1 + q2),
                               m2 * g0 * l2 * torch.cos(q1 + q2)], -1)
        return coriolis + gravity

    def f(self, x, t):
        M = self.mass_matrix(x[:, 1])
        qdd = torch.linalg.solve(M, -self.bias(x))
        return torch.cat([x[:, 2:], qdd], -1)

    def g(self, x, t):
        M = self.mass_matrix(x[:, 1])
        eye = torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)
        return torch.cat([x.new_zeros(x.shape[0], 2, 2), torch.linalg.solve(M, eye)], 1)


class InvArm(TwoLinkArm):
    """The same arm with ``M⁻¹`` by ``torch.linalg.inv`` and ``det`` in a friction term."""

    def f(self, x, t):
        M = self.mass_matrix(x[:, 1])
        Minv = torch.linalg.inv(M)
        damp = 0.01 * torch.linalg.det(M)[:, None] * x[:, 2:]
        return torch.cat([x[:, 2:], (Minv @ (-self.bias(x) - damp)[..., None])[..., 0]], -1)

    def g(self, x, t):
        return torch.cat([x.new_zeros(x.shape[0], 2, 2), torch.linalg.inv(self.mass_matrix(x[:, 1]))], 1)


class Bicycle(System):
    """Kinematic bicycle ``(px, py, ψ, v)``, ``u = (a, tan δ)``; ``ψ̇ = v tan δ / L``."""

    state_dim, control_dim = 4, 2
    defaults = {"wheelbase": 2.5}
    control_bounds = ((-3.0, -0.6), (3.0, 0.6))

    def f(self, x, t):
        return torch.stack([x[:, 3] * torch.cos(x[:, 2]), x[:, 3] * torch.sin(x[:, 2]),
                            torch.zeros_like(x[:, 0]), torch.zeros_like(x[:, 0])], -1)

    def g(self, x, t):
        G = torch.zeros(x.shape[0], 4, 2, dtype=x.dtype)
        G[:, 3, 0] = 1.0
        G[:, 2, 1] = x[:, 3] / self.wheelbase
        return G


class CartPole(System):
    """``(p, θ, ṗ, θ̇)``, ``u`` = cart force (N), in-place buffers."""

    state_dim, control_dim = 4, 1
    defaults = {"mc": 1.0, "mp": 0.1, "length": 0.5, "gravity": 9.81}
    control_bounds = ((-20.0,), (20.0,))

    def f(self, x, t):
        th, dth = x[:, 1], x[:, 3]
        s, c = torch.sin(th), torch.cos(th)
        den = self.mc + self.mp * s ** 2
        out = torch.empty_like(x)
        out[:, :2] = x[:, 2:]
        out[:, 2] = self.mp * s * (self.length * dth ** 2 + self.gravity * c) / den
        out[:, 3] = (-self.mp * self.length * dth ** 2 * c * s - (self.mc + self.mp) * self.gravity * s) / (
            self.length * den)
        return out

    def g(self, x, t):
        s, c = torch.sin(x[:, 1]), torch.cos(x[:, 1])
        den = self.mc + self.mp * s ** 2
        G = torch.zeros(x.shape[0], 4, 1, dtype=x.dtype)
        G[:, 2, 0] = 1 / den
        G[:, 3, 0] = -c / (self.length * den)
        return G


class DoubleIntegrator(System):
    """``(p (d), v (d))``, ``u = v̇`` in ``[-amax, amax]^d``; ``f`` written into a fresh buffer in place."""

    defaults = {"amax": 2.0}

    def __init__(self, d: int = 2, **kw):
        self.state_dim, self.control_dim = 2 * d, d
        self.control_bounds = ((-2.0,) * d, (2.0,) * d)
        super().__init__(**kw)

    def f(self, x, t):
        d = self.control_dim
        out = torch.zeros_like(x)
        out[:, :d] = x[:, d:]
        return out

    def g(self, x, t):
        d = self.control_dim
        return torch.cat([torch.zeros(d, d, dtype=x.dtype), torch.eye(d, dtype=x.dtype)]).expand(x.shape[0], -1, -1)


class Integrator(System):
    """``ṗ = u`` in ``d`` dimensions."""

    def __init__(self, d: int = 2, **kw):
        self.state_dim = self.control_dim = d
        self.control_bounds = ((-1.0,) * d, (1.0,) * d)
        super().__init__(**kw)

    def f(self, x, t):
        return torch.zeros_like(x)

    def g(self, x, t):
        return torch.eye(self.state_dim, dtype=x.dtype).expand(x.shape[0], -1, -1)


# --- barriers ---------------------------------------------------------------------------------------

class Sphere(Barrier):
    """``‖p − c‖ − r`` by ``torch.linalg.norm`` (``p = x[:, idx]``)."""

    def __init__(self, center, radius, index=None):
        super().__init__()
        self.center, self.radius = torch.tensor(center, dtype=F64), radius
        self.index = list(range(len(center))) if index is None else list(index)

    def h(self, x, t):
        return torch.linalg.norm(x[:, self.index] - self.center, dim=-1) - self.radius


class SmoothMinCircles(Barrier):
    """``−logsumexp(−κ hᵢ)/κ`` over squared-distance circles (a smooth min)."""

    def __init__(self, centers, radius, kappa=4.0):
        super().__init__()
        self.centers, self.radius, self.kappa = torch.tensor(centers, dtype=F64), radius, kappa

    def h(self, x, t):
        d2 = ((x[:, None, :2] - self.centers) ** 2).sum(-1) - self.radius ** 2
        return -torch.logsumexp(-self.kappa * d2, dim=-1) / self.kappa


class MaskedFloor(Barrier):
    """A floor ``z >= 0.2``, its value halved where ``x > 1`` by boolean-mask assignment."""

    def h(self, x, t):
        scale = torch.ones_like(x[:, 0])
        scale[x[:, 0] > 1.0] = 0.5  # boolean mask assignment (index_put with a mask)
        return scale * (x[:, 1] - 0.2)


class WhereWall(Barrier):
    """``torch.where`` between two walls by the side of the line: ``y − 0.5·|x| + 1``."""

    def h(self, x, t):
        return torch.where(x[:, 0] > 0, x[:, 1] - 0.5 * x[:, 0] + 1.0, x[:, 1] + 0.5 * x[:, 0] + 1.0)


class BufferedDistance(Barrier):
    """``(px − cx)² + (py − cy)² − r²`` written into a fresh buffer in place, then summed."""

    def __init__(self, center, radius):
        super().__init__()
        self.center, self.radius = center, radius

    def h(self, x, t):
        d = torch.empty(x.shape[0], 2, dtype=x.dtype)
        d[:, 0] = x[:, 0] - self.center[0]
        d[:, 1] = x[:, 1] - self.center[1]
        return (d * d).sum(-1) - self.radius ** 2


class LineTube(Barrier):
    """Stay outside a cylinder around the line through ``a`` along ``d``: ``‖(p − a) × d‖² − r²`` by ``linalg.cross``."""

    def __init__(self, point, direction, radius):
        super().__init__()
        self.point, self.direction, self.radius = torch.tensor(point, dtype=F64), torch.tensor(direction, dtype=F64), radius

    def h(self, x, t):
        c = torch.linalg.cross(x[:, :3] - self.point, self.direction.expand(x.shape[0], 3), dim=-1)
        return (c * c).sum(-1) - self.radius ** 2


class ArmHeight(Barrier):
    """The arm's tip above the floor: ``l1 sin q1 + l2 sin(q1 + q2) + 1.5``."""

    def h(self, x, t):
        return torch.sin(x[:, 0]) + torch.sin(x[:, 0] + x[:, 1]) + 1.5


class Altitude(Barrier):
    """``z − z_min``; ``index`` is ``z``'s entry."""

    def __init__(self, index, low):
        super().__init__()
        self.index, self.low = index, low

    def h(self, x, t):
        return x[:, self.index] - self.low


# --- the catalogue ----------------------------------------------------------------------------------

def _uniform(low, high):
    low, high = torch.tensor(low, dtype=F64), torch.tensor(high, dtype=F64)

    def states(n: int, seed: int = 0):
        gen = torch.Generator().manual_seed(seed)
        x = low + (high - low) * torch.rand(n, len(low), generator=gen, dtype=F64)
        return x, torch.rand(n, generator=gen, dtype=F64)
    return states


def _exp(barrier, system, K=K2):
    return HOCBF.exponential(barrier, system, K=K)


def planar_quadrotor():
    s = PlanarQuadrotor()
    cbfs = [_exp(Altitude(1, 0.2), s), _exp(Sphere((1.0, 1.0), 0.4), s), _exp(Sphere((-1.0, 1.5), 0.3), s)]
    return SafetyFilter(s, cbfs, Toward([0, 1], [2.0, 2.0], 1.0, offset=[2.45, 2.45])), _uniform(
        [-2, 0.3, -0.5, -1, -1, -1], [2, 3, 0.5, 1, 1, 1])


def quadrotor_3d():
    s = Quadrotor3D()
    cbfs = [_exp(Sphere((1.0, 1.0, 1.0), 0.5), s), _exp(Altitude(2, 0.1), s)]
    return SafetyFilter(s, cbfs, Toward([0, 6, 7, 8], [2.0, 0.0, 0.0, 0.0], 1.0, offset=[9.81, 0, 0, 0])), _uniform(
        [-2, -2, 0.2, -1, -1, -1, -0.3, -0.3, -3], [2, 2, 2, 1, 1, 1, 0.3, 0.3, 3])


def arm_solve():
    s = TwoLinkArm()
    return SafetyFilter(s, [_exp(ArmHeight(), s)], Toward([0, 1], [-1.0, 0.5], 5.0)), _uniform(
        [-1, -1, -1, -1], [1, 1, 1, 1])


def arm_inv_det():
    s = InvArm()
    return SafetyFilter(s, [_exp(ArmHeight(), s)], Toward([0, 1], [-1.0, 0.5], 5.0)), _uniform(
        [-1, -1, -1, -1], [1, 1, 1, 1])


def bicycle():
    s = Bicycle()
    cbfs = [_exp(Sphere((5.0, 0.5), 1.0), s), _exp(WhereWall(), s)]
    return SafetyFilter(s, cbfs, Toward([3, 2], [5.0, 0.0], 1.0)), _uniform([-2, -0.5, -0.5, 0.5], [3, 1.5, 0.5, 5])


def cart_pole():
    s = CartPole()
    cbfs = [_exp(Altitude(0, -1.0), s), _exp(hocbf.make_barrier("state-limit", index=0, bound=1.0, side="upper"), s)]
    return SafetyFilter(s, cbfs, Toward([0], [0.8], 10.0)), _uniform([-0.8, -0.3, -1, -1], [0.8, 0.3, 1, 1])


def adaptive_cruise():
    s = hocbf.make_system("adaptive-cruise")
    lin = lambda b: HOCBF(b, s)  # noqa: E731 - relative degree 1: ḣ + h >= 0
    cbfs = [lin(hocbf.make_barrier("headway", T_h=1.8)),
            lin(hocbf.make_barrier("state-limit", index=0, bound=30.0, side="upper")),
            lin(hocbf.make_barrier("state-limit", index=0, bound=0.0, side="lower"))]
    return SafetyFilter(s, cbfs, Toward([0], [25.0], 3000.0)), _uniform([5.0, 5.0], [29.0, 100.0])


def obstacle_in_box():
    s = DoubleIntegrator(3)
    box = hocbf.make_barrier("box", position=(0, 1, 2), low=-2.0, high=2.0)
    cbfs = [_exp(Sphere((0.0, 0.0, 0.0), 0.5, index=(0, 1, 2)), s), _exp(box, s)]
    return SafetyFilter(s, cbfs, Toward([0, 1, 2], [1.5, 1.5, 1.5], 2.0)), _uniform(
        [-1.8, -1.8, -1.8, -1, -1, -1], [1.8, 1.8, 1.8, 1, 1, 1])


def point_8_obstacles():
    s = DoubleIntegrator(3)
    gen = torch.Generator().manual_seed(1)
    centers = (torch.rand(8, 3, generator=gen, dtype=F64) * 4 - 2).tolist()
    cbfs = [_exp(Sphere(c, 0.3, index=(0, 1, 2)), s) for c in centers]
    box = hocbf.make_barrier("box", position=(0, 1, 2), low=-3.0, high=3.0)
    return SafetyFilter(s, cbfs + [_exp(box, s)], Toward([0, 1, 2], [2.5, 2.5, 2.5], 2.0)), _uniform(
        [-2.5] * 3 + [-1] * 3, [2.5] * 3 + [1] * 3)


def unicycle_moving():
    s = hocbf.make_system("unicycle")
    ob = hocbf.make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.0), radius=0.5)
    ctrl = hocbf.make_controller("go-to-goal", system=s, goal=(2.5, 2.5))
    return SafetyFilter(s, [HOCBF.exponential(ob, s, K=[1.0, 6.0])], ctrl), _uniform([-3, -3, -3], [3, 3, 3])


def smooth_min_logsumexp():
    s = DoubleIntegrator(2)
    b = SmoothMinCircles([(1.0, 1.0), (-1.0, 0.5), (0.5, -1.5)], 0.4)
    return SafetyFilter(s, [_exp(b, s)], Toward([0, 1], [2.0, 2.0], 2.0)), _uniform([-2, -2, -1, -1], [2, 2, 1, 1])


def masked_floor():
    s = DoubleIntegrator(2)
    return SafetyFilter(s, [_exp(MaskedFloor(), s)], Toward([0, 1], [2.0, -1.0], 2.0)), _uniform(
        [-2, 0.3, -1, -1], [2, 2, 1, 1])


def inplace_h():
    s = Integrator(2)
    return SafetyFilter(s, [HOCBF(BufferedDistance((0.5, 0.5), 0.4), s)], Toward([0, 1], [2.0, 2.0])), _uniform(
        [-2, -2], [2, 2])


def inplace_f_degree_2():
    s = DoubleIntegrator(2)
    return SafetyFilter(s, [_exp(BufferedDistance((0.5, 0.5), 0.4), s)], Toward([0, 1], [2.0, 2.0], 2.0)), _uniform(
        [-2, -2, -1, -1], [2, 2, 1, 1])


def line_tube_cross():
    s = Integrator(3)
    return SafetyFilter(s, [HOCBF(LineTube((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.5), s)],
                        Toward([0, 1, 2], [1.0, 1.0, 1.0])), _uniform([-2, -2, -2], [2, 2, 2])


def paper_unicycle():
    s = hocbf.make_system("unicycle")
    circle = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5)
    ctrl = hocbf.make_controller("go-to-goal", system=s, goal=(2.5, 2.5))
    return SafetyFilter(s, [HOCBF.exponential(circle, s, K=[1.0, 6.0])], ctrl), _uniform([-3, -3, -3], [3, 3, 3])


#: name -> builder of ``(filter, states)``
CATALOGUE: dict[str, Callable[[], tuple[SafetyFilter, Callable]]] = {
    "planar-quadrotor": planar_quadrotor,
    "quadrotor-3d-rotation": quadrotor_3d,
    "arm-linalg-solve": arm_solve,
    "arm-inv-det": arm_inv_det,
    "bicycle": bicycle,
    "cart-pole": cart_pole,
    "acc-newtons": adaptive_cruise,
    "obstacle-in-box": obstacle_in_box,
    "point-8-obstacles-box": point_8_obstacles,
    "unicycle-moving-obstacle": unicycle_moving,
    "logsumexp-smooth-min": smooth_min_logsumexp,
    "mask-assignment": masked_floor,
    "inplace-h": inplace_h,
    "inplace-f-degree-2": inplace_f_degree_2,
    "cross-line-tube": line_tube_cross,
    "paper-unicycle": paper_unicycle,
}


def path_taken(filt: SafetyFilter) -> str:
    """``"generated"`` where the default filter runs generated code, else ``"autodiff: <why>"``."""
    text = filt.describe()
    return "generated" if text.startswith("rows: generated") else "autodiff: " + text


if __name__ == "__main__":
    import warnings
    warnings.simplefilter("ignore")
    for name, build in CATALOGUE.items():
        try:
            filt, states = build()
            x, t = states(8)
            filt(x, t)
            print(f"{name:28s} {path_taken(filt)[:300]}", flush=True)
        except Exception as exc:  # noqa: BLE001 - a survey
            print(f"{name:28s} ERROR {type(exc).__name__}: {exc}"[:300], flush=True)
