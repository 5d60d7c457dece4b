"""``hocbf/Unicycle-v0``: the paper's unicycle, goal and start region; a static or a moving obstacle."""
from __future__ import annotations

import gymnasium as gym

from .env import HocbfEnv, Reward

UNICYCLE_ID = "hocbf/Unicycle-v0"


def make_unicycle(moving_obstacle: bool = False, r: float = 0.1, L: float = 0.1, u: float = 1.0,
                  dt: float = 0.2, steps: int = 1000, reward: Reward | None = None) -> HocbfEnv:
    """Experiment 1's circle (radius 1.5 at the origin) or, ``moving_obstacle``, experiment 3's (radius 0.5
    from ``(−2, 0)`` at 0.06 along +x); the goal box ``|p − (2.5, 2.5)|∞ <= 0.25``; starts in ``[−2.5, −1.5]²``
    heading to the goal ± N(0, 0.1²)."""
    from hocbf_plugins.circle import Circle
    from hocbf_plugins.moving_circle import MovingCircle
    from hocbf_plugins.unicycle import Unicycle

    from ..goal import BoxGoal
    from ..study.sampler import BoxSampler

    goal = (2.5, 2.5)
    barrier = (MovingCircle(center=(-2.0, 0.0), velocity=(0.06, 0.0), radius=0.5) if moving_obstacle
               else Circle(center=(0.0, 0.0), radius=1.5))
    system = Unicycle(r=r, L=L, u=u, control_bounds=((-1.0,), (1.0,)))
    sampler = BoxSampler(3, (-2.5, -2.5), (-1.5, -1.5), heading="goal", heading_std=0.1, goal=goal)
    return HocbfEnv(system, [barrier], BoxGoal(goal, 0.25), sampler, dt, steps, reward)


def register_envs() -> None:
    """Register ``hocbf/Unicycle-v0`` (``gym.make(UNICYCLE_ID, moving_obstacle=True)``), once."""
    if UNICYCLE_ID not in gym.registry:
        gym.register(UNICYCLE_ID, entry_point=make_unicycle, disable_env_checker=False)
