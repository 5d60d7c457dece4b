"""The benchmarked problems (the paper's experiments) and the peers written as their users would.

* `unicycle_filter`: experiment 1, unicycle + circle, ECBF ``ḧ + 6ḣ + h >= 0``, ``|ω| <= 1``.
* `experiment2_filter`: three barriers (two circles, an ellipse) + the box.
* `experiment3`: the moving obstacle; real ``u = 0.7``.
* `numpy_qpsolvers_*`: hand-derived Lie derivatives in numpy, one ``qpsolvers.solve_qp`` per state.
* `cbfpy_filter`: the same problem in cbfpy (JAX, jit), when it is installed.
"""
from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import numpy as np
import qpsolvers
import torch

import hocbf
from hocbf import HOCBF, BoxGoal, SafetyFilter

GOAL_XY = (2.5, 2.5)
GOAL = BoxGoal(GOAL_XY, 0.25)
K = [1.0, 6.0]


def unicycle_filter(solver: str = "closed-form", fast: bool = False, system=None) -> SafetyFilter:
    """Experiment 1's filter on the nominal unicycle."""
    system = system or hocbf.make_system("unicycle")
    circle = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5)
    ctrl = hocbf.make_controller("go-to-goal", system=system, goal=GOAL_XY)
    return SafetyFilter(system, [HOCBF.exponential(circle, system, K=K)], ctrl, solver=solver, fast=fast)


def default_filter() -> SafetyFilter:
    """Experiment 1's filter as a new user writes it: ``SafetyFilter(system, cbfs, controller)``."""
    system = hocbf.make_system("unicycle")
    circle = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5)
    ctrl = hocbf.make_controller("go-to-goal", system=system, goal=GOAL_XY)
    return SafetyFilter(system, [HOCBF.exponential(circle, system, K=K)], ctrl)


EXP2_BARRIERS = (("circle", {"center": (-2.0, 1.0), "radius": 0.5}),
                 ("circle", {"center": (1.0, 1.0), "radius": 1.0}),
                 ("ellipse", {"center": (-1.0, -1.0), "axes": (1.0, 0.5)}))


def experiment2_filter(solver: str = "daqp", fast: bool = False) -> SafetyFilter:
    """Experiment 2: three barriers and the input box (one control)."""
    system = hocbf.make_system("unicycle")
    cbfs = [HOCBF.exponential(hocbf.make_barrier(name, **kw), system, K=K) for name, kw in EXP2_BARRIERS]
    ctrl = hocbf.make_controller("go-to-goal", system=system, goal=GOAL_XY)
    return SafetyFilter(system, cbfs, ctrl, solver=solver, fast=fast)


def experiment3(fast: bool = False, learned: bool = False, members: int = 1,
                hidden: tuple[int, ...] = (200, 200)) -> tuple[SafetyFilter, hocbf.System]:
    """Experiment 3's filter (optionally with an untrained 2×200 MLP residual, or an ensemble of ``members``
    of them with a calibrated-looking margin) and the real system."""
    system = hocbf.make_system("unicycle")
    bar = hocbf.make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.0), radius=0.5)
    cbf = HOCBF.exponential(bar, system, K=K)
    ctrl = hocbf.make_controller("go-to-goal", system=system, goal=GOAL_XY)
    filt = SafetyFilter(system, [cbf], ctrl, fast=fast)
    if learned:
        from hocbf.learning.mlp import MLPResidual

        torch.manual_seed(0)
        from hocbf.learning.trainer import member_widths

        # members of hidden/√K widths, as TrainConfig.ensemble trains them (one network's budget)
        model = MLPResidual.for_hocbf(cbf, members=members, hidden=member_widths(hidden, members))
        with torch.no_grad():  # small outputs, as a trained remainder's (an untrained one drives chaos)
            if members == 1:
                last = [m for m in model.modules() if isinstance(m, torch.nn.Linear)][-1]
                last.weight.mul_(0.01)
                last.bias.zero_()
            else:
                model.net.weights[-1].mul_(0.01)
                model.net.biases[-1].zero_()
                model.kappa.fill_(2.0)
                model.trust_level.fill_(1.0)
        filt = filt.with_residuals([model])
    return filt, system.with_params(u=0.7)


def starts(n: int, seed: int = 0) -> torch.Tensor:
    """The paper's starts: uniform in ``[-2.5, -1.5]²``, heading to the goal plus N(0, 0.1²): ``(n, 3)``."""
    g = torch.Generator().manual_seed(seed)
    p = -2.5 + torch.rand(n, 2, generator=g, dtype=torch.float64)
    heading = torch.atan2(GOAL_XY[1] - p[:, 1], GOAL_XY[0] - p[:, 0]) + 0.1 * torch.randn(n, generator=g, dtype=torch.float64)
    return torch.cat([p, heading[:, None]], dim=1)


def states(B: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``B`` states in the workspace and times: ``(B, 3)``, ``(B,)``."""
    g = torch.Generator().manual_seed(seed)
    x = torch.empty(B, 3, dtype=torch.float64)
    x[:, :2] = -3 + 6 * torch.rand(B, 2, generator=g, dtype=torch.float64)
    x[:, 2] = math.pi * (2 * torch.rand(B, generator=g, dtype=torch.float64) - 1)
    return x, torch.zeros(B, dtype=torch.float64)


def exactness_states(B: int = 200, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``B`` states where experiment 1's QP is mostly *active inside the box* (the row binds and ``|ω| < 0.99``:
    the only states where an error in the QP's multiplier shows), the rest from `states`: ``(B, 3)``, ``(B,)``.

    Drawn from a ring around the circle (radius 1.5) heading toward it; ``3B/4`` of them active inside the box
    (`exactness_mix` counts them)."""
    g = torch.Generator().manual_seed(seed)
    n = 40 * B
    radius = 1.5 + 1.2 * torch.rand(n, generator=g, dtype=torch.float64)
    angle = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    heading = angle + math.pi + 1.2 * (2 * torch.rand(n, generator=g, dtype=torch.float64) - 1)
    pool = torch.stack([radius * torch.cos(angle), radius * torch.sin(angle),
                        (heading + math.pi) % (2 * math.pi) - math.pi], 1)
    active = exactness_mix(pool)["active_inside"]
    want = (3 * B) // 4
    chosen = pool[active][:want]
    if len(chosen) < want:
        raise RuntimeError(f"only {len(chosen)} of {n} ring states are active inside the box; widen the ring")
    rest, _ = states(B - want, seed)
    return torch.cat([chosen, rest]), torch.zeros(B, dtype=torch.float64)


def exactness_mix(x: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per state of ``x: (B, 3)`` under experiment 1's autodiff filter: ``active_inside`` (the row binds and
    ``|ω| < 0.99``), ``at_bound`` (``|ω| >= 0.99``), ``inactive`` (``u`` is the nominal one), ``infeasible``."""
    res = unicycle_filter().filter(x, torch.zeros(len(x), dtype=torch.float64))
    u, k = res.u[:, 0], res.u_nominal[:, 0]
    feasible = res.status == 0
    moved = (u - k).abs() > 1e-9
    inside = u.abs() < 0.99
    return {"active_inside": feasible & moved & inside, "at_bound": feasible & moved & ~inside,
            "inactive": feasible & ~moved, "infeasible": ~feasible}


def exactness_counts(x: torch.Tensor) -> dict[str, int]:
    """How many of ``x`` fall in each class of `exactness_mix` (what a benchmark's JSON records)."""
    return {f"states_{name}": int(mask.sum()) for name, mask in exactness_mix(x).items()}


# the numpy + qpsolvers user -------------------------------------------------------------------

R, L, U = 0.1, 0.1, 1.0


def _heading(x: np.ndarray) -> float:
    bearing = math.atan2(GOAL_XY[1] - x[1], GOAL_XY[0] - x[0])
    return L / R * 0.5 * ((bearing - x[2] + math.pi) % (2 * math.pi) - math.pi)


def _ecbf_row(x: np.ndarray, center: tuple[float, float], Q: np.ndarray, level: float) -> tuple[np.ndarray, float]:
    """``a·u >= b`` of ``h = dᵀQd − level`` by hand: ``ḣ = 2dᵀQv``, ``ḧ = 2vᵀQv + 2dᵀQ v̇``."""
    s, c = math.sin(x[2]), math.cos(x[2])
    d = x[:2] - center
    v = R * U * np.array([c, s])
    dv = R * U * np.array([-s, c]) * (R / L)  # ∂v/∂θ · θ̇ per unit ω
    h = d @ Q @ d - level
    hd = 2 * d @ Q @ v
    a = np.array([2 * d @ Q @ dv])
    return a, -(2 * v @ Q @ v + K[1] * hd + K[0] * h)


def numpy_qpsolvers_step(x: np.ndarray, barriers=(((0.0, 0.0), np.eye(2), 2.25),), solver: str = "daqp") -> np.ndarray:
    """One state the way a numpy user writes it: hand-derived rows, then ``qpsolvers.solve_qp``."""
    k = _heading(x)
    rows = [_ecbf_row(x, c, Q, lvl) for c, Q, lvl in barriers]
    G = -np.array([a for a, _ in rows])
    h = -np.array([b for _, b in rows])
    lb, ub = np.array([-1.0]), np.array([1.0])
    u = qpsolvers.solve_qp(np.eye(1), np.array([-k]), G, h, lb=lb, ub=ub, solver=solver)
    if u is None:  # infeasible: the slack-relaxed QP, penalty 1e6, as hocbf's "slack" policy
        q = len(rows)
        P = np.diag(np.r_[1.0, np.full(q, 1e6)])
        Gs = np.hstack([G, -np.eye(q)])
        x = qpsolvers.solve_qp(P, np.r_[-k, np.zeros(q)], Gs, h, lb=np.r_[lb, np.full(q, -np.inf)],
                               ub=np.r_[ub, np.full(q, np.inf)], solver=solver)
        u = x[:1]
    return u


EXP2_NUMPY = (((-2.0, 1.0), np.eye(2), 0.25), ((1.0, 1.0), np.eye(2), 1.0), ((-1.0, -1.0), np.diag([1.0, 4.0]), 1.0))


# cbfpy ----------------------------------------------------------------------------------------

def cbfpy_reason() -> str | None:
    """Why cbfpy cannot be benchmarked here (``None``: it can)."""
    try:
        import cbfpy  # noqa: F401
        import jax
    except ImportError as exc:
        return f"cbfpy is not installed ({exc}); pip install '.[bench]' adds it"
    if not jax.config.jax_enable_x64:
        return "JAX was imported without x64 before the benchmarks set JAX_ENABLE_X64=1"
    return None


def cbfpy_filter(solver_tol: float = 1e-3):
    """cbfpy's safety filter of experiment 1 (its default QP tolerance), jitted: ``(z) → u`` and its vmap."""
    os.environ.setdefault("JAX_ENABLE_X64", "1")
    import jax
    import jax.numpy as jnp
    from cbfpy import CBF, CBFConfig

    c1, c2 = sorted((-np.roots([1.0, K[1], K[0]]).real).tolist(), reverse=True)

    class UnicycleConfig(CBFConfig):
        def __init__(self):
            super().__init__(n=3, m=1, u_min=[-1.0], u_max=[1.0], solver_tol=solver_tol)

        def f(self, z):
            return jnp.array([R * U * jnp.cos(z[2]), R * U * jnp.sin(z[2]), 0.0])

        def g(self, z):
            return jnp.array([[0.0], [0.0], [R / L]])

        def h_2(self, z):
            return jnp.array([z[0] ** 2 + z[1] ** 2 - 1.5**2])

        def alpha(self, h):  # ψ_1 = ḣ + c_1 h (alpha_2), then ψ̇_1 + c_2 ψ_1 >= 0 (alpha)
            return c2 * h

        def alpha_2(self, h):
            return c1 * h

    cbf = CBF.from_config(UnicycleConfig())

    def heading(z):
        bearing = jnp.arctan2(GOAL_XY[1] - z[1], GOAL_XY[0] - z[0])
        return jnp.array([L / R * 0.5 * (jnp.remainder(bearing - z[2] + jnp.pi, 2 * jnp.pi) - jnp.pi)])

    def step(z):
        return cbf.safety_filter(z, heading(z))

    return jax.jit(step), jax.jit(jax.vmap(step))


def peer_errors(got: np.ndarray, x: torch.Tensor) -> dict[str, float]:
    """A peer's ``u: (B,)`` against the exact filter: worst error where the QP is feasible, and where not."""
    res = unicycle_filter().filter(x, torch.zeros(len(x), dtype=torch.float64))
    err = np.abs(got - res.u.numpy()[:, 0])
    feasible = res.status.numpy() == 0
    return {"max_error_vs_autodiff": float(err[feasible].max(initial=0.0)),
            "max_error_vs_autodiff_infeasible": float(err[~feasible].max(initial=0.0)),
            "infeasible_states": int((~feasible).sum())}


# several rows and inputs (issue 10): the problems a new user brings first -----------------------

from hocbf import Barrier, Controller, System  # noqa: E402


class DoubleIntegrator3D(System):
    """``ṗ = v``, ``v̇ = u``: state ``(p (3), v (3))``, acceleration ``u: (3,)`` in ``[-1, 1]³``."""

    state_dim, control_dim = 6, 3
    control_bounds = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))

    def f(self, x, t):
        return torch.cat([x[:, 3:], torch.zeros_like(x[:, 3:])], dim=-1)

    def g(self, x, t):
        eye = torch.eye(3, dtype=x.dtype, device=x.device).expand(x.shape[0], 3, 3)
        return torch.cat([torch.zeros_like(eye), eye], dim=1)


class Face(Barrier):
    """One face of the box ``|p_axis| <= half``: ``h = half − side·p_axis`` (``side = ±1``)."""

    def __init__(self, axis: int, side: float, half: float = 1.0) -> None:
        self.axis, self.side, self.half = axis, float(side), float(half)

    @property
    def name(self) -> str:
        return f"face[{'+' if self.side > 0 else '-'}{'xyz'[self.axis] if self.axis < 3 else self.axis}]"

    def h(self, x, t):
        return self.half - self.side * x[:, self.axis]


class MovingSphere(Barrier):
    """Outside a sphere of radius ``r`` moving at ``velocity`` from ``center``: ``h = ‖p − c(t)‖² − r²``."""

    def __init__(self, center=(0.0, 0.0, 0.5), velocity=(0.1, 0.0, 0.0), radius: float = 0.3) -> None:
        self.center = torch.tensor(center, dtype=torch.float64)
        self.velocity = torch.tensor(velocity, dtype=torch.float64)
        self.radius = float(radius)

    def h(self, x, t):
        d = x[:, :3] - self.center.to(x) - t[:, None] * self.velocity.to(x)
        return (d * d).sum(-1) - self.radius**2


class PD3(Controller):
    """``u = kp (goal − p) − kd v`` towards a goal outside the box, so the faces bind."""

    def __init__(self, goal=(1.5, -1.4, 0.8), kp: float = 1.0, kd: float = 1.5, dim: int = 3) -> None:
        self.goal, self.kp, self.kd, self.dim = torch.tensor(goal, dtype=torch.float64), kp, kd, dim

    def __call__(self, x, t):
        return self.kp * (self.goal.to(x) - x[:, :self.dim]) - self.kd * x[:, self.dim:]


def box3d_filter(solver: str = "auto", obstacle: bool = False, **kwargs) -> SafetyFilter:
    """A 3-D double integrator kept in ``|p| <= 1`` by 6 barriers of relative degree 2 (+ a moving sphere: 7)."""
    system = DoubleIntegrator3D()
    bars = [Face(i, s) for i in range(3) for s in (1.0, -1.0)] + ([MovingSphere()] if obstacle else [])
    cbfs = [HOCBF.exponential(bar, system, K=[1.0, 2.0]) for bar in bars]
    return SafetyFilter(system, cbfs, PD3(), solver=solver, **kwargs)


class SingleIntegrator3(System):
    """Three joints ``q̇ = u``, ``|u| <= 1``."""

    state_dim, control_dim = 3, 3
    control_bounds = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))

    def f(self, x, t):
        return torch.zeros_like(x)

    def g(self, x, t):
        return torch.eye(3, dtype=x.dtype, device=x.device).expand(x.shape[0], 3, 3)


class JointP(Controller):
    """``u = kp (goal − q)``."""

    def __init__(self, goal=(2.0, -2.0, 0.5), kp: float = 2.0) -> None:
        self.goal, self.kp = torch.tensor(goal, dtype=torch.float64), kp

    def __call__(self, x, t):
        return self.kp * (self.goal.to(x) - x)


def joints_filter(solver: str = "auto", **kwargs) -> SafetyFilter:
    """Joint limits ``|q_i| <= 1`` of a 3-joint single integrator: 6 rows of relative degree 1."""
    system = SingleIntegrator3()
    cbfs = [HOCBF.exponential(Face(i, s), system, K=[2.0]) for i in range(3) for s in (1.0, -1.0)]
    return SafetyFilter(system, cbfs, JointP(), solver=solver, **kwargs)


# adaptive cruise control in SI units (Ames et al. 2014): x = (D, v, v0), u the wheel force in N
MASS, GRAVITY, T_H = 1650.0, 9.81, 1.8
F0, F1, F2 = 0.1, 5.0, 0.25  # rolling resistance F_r = f0 + f1 v + f2 v² (N)


class Cruise(System):
    """``Ḋ = v0 − v``, ``v̇ = (u − F_r(v))/M``, ``v̇0 = 0``; ``|u| <= 0.3 M g`` (N)."""

    state_dim, control_dim = 3, 1
    control_bounds = ((-0.3 * MASS * GRAVITY,), (0.3 * MASS * GRAVITY,))

    def f(self, x, t):
        v = x[:, 1]
        return torch.stack([x[:, 2] - v, -(F0 + F1 * v + F2 * v * v) / MASS, torch.zeros_like(v)], dim=-1)

    def g(self, x, t):
        g = torch.zeros(x.shape[0], 3, 1, dtype=x.dtype, device=x.device)
        g[:, 1, 0] = 1.0 / MASS
        return g


class Headway(Barrier):
    """``h = D − T_H v``: keep a time headway of ``T_H`` seconds."""

    def h(self, x, t):
        return x[:, 0] - T_H * x[:, 1]


class CruiseAt(Controller):
    """Cruise at 22 m/s: ``u = F_r(v) − M (v − 22)/2`` clipped to ±1e4 N."""

    def __call__(self, x, t):
        v = x[:, 1:2]
        return (F0 + F1 * v + F2 * v * v - MASS * 0.5 * (v - 22.0)).clamp(-1e4, 1e4)


def cruise_filter(solver: str = "auto", **kwargs) -> SafetyFilter:
    """The one-row adaptive cruise control in newtons, ``ḣ + h >= 0``."""
    system = Cruise()
    return SafetyFilter(system, [HOCBF.exponential(Headway(), system, K=[1.0])], CruiseAt(), solver=solver, **kwargs)


def box_states(B: int, n: int, seed: int = 0, spread: float = 1.2) -> tuple[torch.Tensor, torch.Tensor]:
    """``B`` states ``(p, v)`` with ``p`` in ``[-0.95, 0.95]^d`` and ``v`` in ``[-spread, spread]^d``: ``(B, n)``, ``(B,)``."""
    g = torch.Generator().manual_seed(seed)
    d = n // 2
    x = torch.cat([0.95 * (2 * torch.rand(B, d, generator=g, dtype=torch.float64) - 1),
                   spread * (2 * torch.rand(B, n - d, generator=g, dtype=torch.float64) - 1)], dim=1)
    return x, torch.rand(B, generator=g, dtype=torch.float64)


def joint_states(B: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``B`` joint states in ``[-1, 1]³``: ``(B, 3)``, ``(B,)``."""
    g = torch.Generator().manual_seed(seed)
    return 2 * torch.rand(B, 3, generator=g, dtype=torch.float64) - 1, torch.zeros(B, dtype=torch.float64)


def cruise_states(B: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``B`` states ``(D, v, v0)``: ``D`` in [5, 100] m, ``v`` in [10, 35] m/s, ``v0`` in [10, 25] m/s."""
    g = torch.Generator().manual_seed(seed)
    r = torch.rand(B, 3, generator=g, dtype=torch.float64)
    lo, hi = torch.tensor([5.0, 10.0, 10.0], dtype=torch.float64), torch.tensor([100.0, 35.0, 25.0], dtype=torch.float64)
    return lo + (hi - lo) * r, torch.zeros(B, dtype=torch.float64)


def quadprog_u(res, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """quadprog's ``u: (B, m)`` on a `FilterResult`'s own rows and box, and which states it solved (feasible):
    the tests' one reference, ``tests/reference_qp.py``."""
    tests = str(Path(__file__).resolve().parents[1] / "tests")
    if tests not in sys.path:
        sys.path.append(tests)
    from reference_qp import solve_batch

    return solve_batch(res.u_nominal.numpy(), res.a.numpy(), res.b.numpy(), lb, ub)


def relative_error_vs_quadprog(filt: SafetyFilter, x: torch.Tensor, t: torch.Tensor) -> float:
    """The worst ``|u − u_quadprog| / (1 + |u_quadprog|)`` of ``filt`` over the states it solves as feasible."""
    res = filt.filter(x, t)
    lb, ub = (np.asarray(v, dtype=np.float64) for v in filt.system.control_bounds)
    ref, ok = quadprog_u(res, lb, ub)
    feasible = (res.status.numpy() == 0) & ok
    return float((np.abs(res.u.numpy() - ref) / (1 + np.abs(ref)))[feasible].max(initial=0.0))


MULTI = {"box3d": (lambda **kw: box3d_filter(**kw), lambda B, s=0: box_states(B, 6, s)),
         "box3d-obstacle": (lambda **kw: box3d_filter(obstacle=True, **kw), lambda B, s=0: box_states(B, 6, s)),
         "joints": (joints_filter, joint_states),
         "cruise": (cruise_filter, cruise_states)}


def cbfpy_multi(name: str):
    """cbfpy's filter of ``MULTI[name]`` (demos' settings), jitted: ``(z) → u`` and its vmap; or why there is none.

    Not run here (cbfpy is not installed on the development machine): written from cbfpy 0.1's
    `CBFConfig` (``h_1`` rows of relative degree 1, ``h_2`` of degree 2, ``alpha``/``alpha_2``).
    """
    if name == "box3d-obstacle":
        return None, "a time-varying barrier: cbfpy's h(z) takes no time"
    os.environ.setdefault("JAX_ENABLE_X64", "1")
    import jax
    import jax.numpy as jnp
    from cbfpy import CBF, CBFConfig

    if name == "box3d":
        class Config(CBFConfig):
            def __init__(self):
                super().__init__(n=6, m=3, u_min=[-1.0] * 3, u_max=[1.0] * 3)

            def f(self, z):
                return jnp.concatenate([z[3:], jnp.zeros(3)])

            def g(self, z):
                return jnp.vstack([jnp.zeros((3, 3)), jnp.eye(3)])

            def h_2(self, z):
                return jnp.concatenate([1.0 - z[:3], 1.0 + z[:3]])

            def alpha(self, h):  # s² + 2s + 1: c_1 = c_2 = 1
                return h

            def alpha_2(self, h):
                return h

        goal = jnp.array([1.5, -1.4, 0.8])
        nominal = lambda z: (goal - z[:3]) - 1.5 * z[3:]  # noqa: E731
    elif name == "joints":
        class Config(CBFConfig):
            def __init__(self):
                super().__init__(n=3, m=3, u_min=[-1.0] * 3, u_max=[1.0] * 3)

            def f(self, z):
                return jnp.zeros(3)

            def g(self, z):
                return jnp.eye(3)

            def h_1(self, z):
                return jnp.concatenate([1.0 - z, 1.0 + z])

            def alpha(self, h):
                return 2.0 * h

        goal = jnp.array([2.0, -2.0, 0.5])
        nominal = lambda z: 2.0 * (goal - z)  # noqa: E731
    else:  # cruise
        class Config(CBFConfig):
            def __init__(self):
                super().__init__(n=3, m=1, u_min=[-0.3 * MASS * GRAVITY], u_max=[0.3 * MASS * GRAVITY])

            def f(self, z):
                return jnp.array([z[2] - z[1], -(F0 + F1 * z[1] + F2 * z[1] ** 2) / MASS, 0.0])

            def g(self, z):
                return jnp.array([[0.0], [1.0 / MASS], [0.0]])

            def h_1(self, z):
                return jnp.array([z[0] - T_H * z[1]])

            def alpha(self, h):
                return h

        def nominal(z):
            v = z[1]
            return jnp.clip(jnp.array([F0 + F1 * v + F2 * v * v - MASS * 0.5 * (v - 22.0)]), -1e4, 1e4)

    cbf = CBF.from_config(Config())

    def step(z):
        return cbf.safety_filter(z, nominal(z))

    return (jax.jit(step), jax.jit(jax.vmap(step))), None
