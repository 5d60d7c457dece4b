"""The mujoco-unicycle plant: at low speed it drives like the paper's unicycle (and would not with a wrong
ω-to-wheel map), a lost (unstable) world is marked while the others go on, a missing engine names the extra."""
from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch

from hocbf import ConfigError, make_system, simulate_plant
from hocbf.plant import ModelPlant, wrap

DT, STEPS = 0.2, 100  # 20 time units
#: the stated tolerance: final position within 2% of the path length, heading within 4% of the turned angle
POS_TOL, TURN_TOL = 0.02, 0.04


def starts() -> torch.Tensor:
    return torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, math.pi / 2], [0.0, 0.0, 0.3], [-1.0, 0.5, -2.0]],
                        dtype=torch.float64)


OMEGA = torch.tensor([[0.0], [0.0], [0.5], [-1.0]], dtype=torch.float64)  # two straight runs, two turns


def mismatch(plant, u: float, r: float = 0.1, L: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Final position error / path length and heading error / turned angle, per run, against the unicycle."""
    got = simulate_plant(plant, lambda y, t: OMEGA, starts(), DT, STEPS).x[:, -1]
    ref = simulate_plant(ModelPlant(make_system("unicycle", r=r, L=L, u=u)), lambda y, t: OMEGA, starts(),
                         DT, STEPS).x[:, -1]
    path = r * u * DT * STEPS
    turned = (r / L) * OMEGA[:, 0].abs() * DT * STEPS
    pos = (got[:, :2] - ref[:, :2]).norm(dim=1) / path
    head = (got[:, 2] - ref[:, 2]).abs() / torch.clamp(turned, min=1.0)
    return pos.numpy(), head.numpy()


@pytest.fixture
def robot():
    pytest.importorskip("mujoco")
    from hocbf_plugins.mujoco_unicycle import MujocoUnicycle

    return MujocoUnicycle(r=0.1, L=0.1, u=0.5)


def test_low_speed_runs_and_turns_match_the_unicycle(robot):
    pos, head = mismatch(robot, 0.5)
    assert pos.max() < POS_TOL and head.max() < TURN_TOL, (pos, head)


@pytest.mark.parametrize("r, L", [(0.1, 0.2), (0.08, 0.25)])
def test_a_wheel_radius_other_than_the_axle_turns_at_r_over_L(r, L):
    """``r ≠ L``: a wheel map scaled by ``r/L``, or an XML axle of length ``r``, turns at the wrong rate."""
    pytest.importorskip("mujoco")
    from hocbf_plugins.mujoco_unicycle import MujocoUnicycle

    robot = MujocoUnicycle(r=r, L=L, u=0.5)
    assert f'pos="0 {-L / 2} 0"' in robot.xml and f'pos="0 {L / 2} 0"' in robot.xml  # the axle is L long
    assert robot.wheel_speeds(np.array([0.4])).tolist() == [[0.7, 0.3]]  # u ± ω/2, whatever r and L
    pos, head = mismatch(robot, 0.5, r=r, L=L)
    assert pos.max() < POS_TOL and head.max() < TURN_TOL, (pos, head)


@pytest.mark.parametrize("wrong", [
    lambda self, w: np.stack([self.u - 0.5 * w, self.u + 0.5 * w], 1),  # the wheels swapped (sign of ω)
    lambda self, w: np.stack([self.u + w, self.u - w], 1),               # ω per wheel, not ω/2 (scale)
    lambda self, w: np.stack([self.u + 0.25 * w, self.u - 0.25 * w], 1),  # half the turn rate
])
def test_a_wrong_omega_to_wheel_map_fails_the_comparison(robot, monkeypatch, wrong):
    monkeypatch.setattr(type(robot), "wheel_speeds", wrong)
    pos, head = mismatch(robot, 0.5)
    assert not (pos.max() < POS_TOL and head.max() < TURN_TOL), (pos, head)


def test_an_unstable_world_is_marked_and_the_others_go_on(tmp_path, monkeypatch):
    pytest.importorskip("mujoco")
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT here
    from hocbf_plugins.mujoco_unicycle import MujocoUnicycle

    plant = MujocoUnicycle(mass=1e-4, kv=1e4, torque=1e4, timestep=0.05)  # stiff enough to blow up when turning
    traj = simulate_plant(plant, lambda y, t: OMEGA, starts(), DT, 30)
    assert traj.nonfinite.tolist() == [False, False, True, True]
    assert traj.steps[:2].tolist() == [30, 30] and bool(torch.isfinite(traj.x).all())
    assert float(traj.x[0, -1, 0]) == pytest.approx(0.1 * 1.0 * DT * 30, rel=0.02)  # the straight run drove on


def test_seeded_noisy_robot_repeats(robot):
    runs = [simulate_plant(wrap(robot, noise_std=0.01, delay=1), lambda y, t: OMEGA, starts(), DT, 20).y
            for _ in range(2)]
    assert torch.equal(runs[0], runs[1])


def test_mocap_obstacles_move_with_time():
    pytest.importorskip("mujoco")
    from hocbf_plugins.mujoco_unicycle import MujocoUnicycle

    plant = MujocoUnicycle(obstacles=[{"center": [-2.0, 0.0], "radius": 0.5, "velocity": [0.06, 0.0]}])
    plant.reset(starts())
    for _ in range(50):
        plant.step(OMEGA, DT)
    data = plant.scene(0)
    assert data.mocap_pos[0, :2].tolist() == pytest.approx([-2.0 + 0.06 * 10.0, 0.0])


def test_missing_mujoco_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)
    from hocbf_plugins import mujoco_unicycle

    with pytest.raises(ConfigError, match=r'pip install "hocbf\[mujoco\]"'):
        mujoco_unicycle.MujocoUnicycle()
