"""The checkpointed differentiable rollout (issue 25, item 3): ``differentiable="checkpoint"``.

It gives the numbers and the gradients of ``differentiable=True`` (to 1e-10 relative, with respect to the start
and to a run-time parameter the filter closes over), its graph holds one state per segment of ``⌈√steps⌉``
steps, not every step's, and the backward pass runs every step once more; bad values are named errors.
Run as a script, it prints what the graph holds and the time of both variants on a 200-step rollout.
"""
from __future__ import annotations

import time

import pytest
import torch

from hocbf import HOCBF, BoxGoal, ConfigError, SafetyFilter, make_barrier, make_controller, make_system, simulate
from hocbf.plant import MeasurementNoise, ModelPlant, simulate_plant
from hocbf.plant.rollout import segment_length

GOAL = torch.tensor([2.5, 2.5], dtype=torch.float64)


def moving_obstacle_filter() -> SafetyFilter:
    """Experiment 3's filter on the nominal unicycle: the moving disc, ECBF ``K = [1, 6]``, go-to-goal."""
    system = make_system("unicycle")
    bar = make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.0), radius=0.5)
    ctrl = make_controller("go-to-goal", system=system, goal=(2.5, 2.5), k=0.5)
    return SafetyFilter(system, [HOCBF.exponential(bar, system, (1.0, 6.0))], ctrl, solver="closed-form")


def starts(n: int) -> torch.Tensor:
    """``n`` starts below the obstacle's path, heading for the goal (the row binds on the way): ``(n, 3)``."""
    g = torch.Generator().manual_seed(0)
    p = torch.stack([-1.4 + 0.4 * torch.rand(n, generator=g, dtype=torch.float64),
                     -0.9 + 0.3 * torch.rand(n, generator=g, dtype=torch.float64)], 1)
    heading = torch.atan2(GOAL[1] - p[:, 1], GOAL[0] - p[:, 0])
    return torch.cat([p, heading[:, None]], 1)


def loss_of(traj) -> torch.Tensor:
    """The final states' distance to the goal, plus the closest approach: a scalar."""
    return (traj.x[:, -1, :2] - GOAL).norm(dim=1).sum() + traj.min_h.sum()


def gradients(mode, steps: int, x0: torch.Tensor) -> tuple[object, torch.Tensor, torch.Tensor]:
    """The rollout of ``mode`` and the gradients of `loss_of` with respect to ``x0`` and the obstacle's centre."""
    filt, real = moving_obstacle_filter(), make_system("unicycle", u=0.7)
    center = torch.tensor([-2.0, 0.0], dtype=torch.float64, requires_grad=True)
    filt.update({"moving-circle.center": center})
    xg = x0.clone().requires_grad_(True)
    traj = simulate(real, filt, xg, 0.2, steps, differentiable=mode)
    return (traj, *torch.autograd.grad(loss_of(traj), (xg, center)))


def saved_bytes(*outputs: torch.Tensor) -> int:
    """The bytes of the tensors the autograd graph of ``outputs`` holds for its backward pass (each storage once)."""
    seen, storages, todo = set(), {}, [v.grad_fn for v in outputs if v.grad_fn is not None]
    while todo:
        node = todo.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        held = list(getattr(node, "saved_tensors", ()))  # a custom Function's (`ctx.save_for_backward`)
        for name in dir(node):
            if name.startswith("_saved_"):
                value = getattr(node, name)
                values = value if isinstance(value, (tuple, list)) else [value]
                held += [v for v in values if isinstance(v, torch.Tensor)]
        for v in held:
            try:
                storage = v.untyped_storage()
                storages[storage.data_ptr(), storage.nbytes()] = storage.nbytes()
            except RuntimeError:  # a tensor without a storage of its own
                storages[id(v), 0] = v.numel() * v.element_size()
        todo += [nxt for nxt, _ in node.next_functions]
    return sum(storages.values())


def test_the_checkpointed_rollout_gives_the_full_graph_s_numbers_and_gradients():
    x0 = starts(3)
    full, gx, gc = gradients(True, 40, x0)
    ckpt, gx_c, gc_c = gradients("checkpoint", 40, x0)
    assert segment_length(40) == 7  # six segments of 7 steps, the last of 5
    for name in ("x", "u", "h", "min_h", "steps", "infeasible"):
        assert torch.equal(getattr(full, name).detach(), getattr(ckpt, name).detach()), name
    assert float(full.min_h.detach().min()) < 0.5 and gc.abs().max() > 1e-2  # the obstacle steered the rollout
    torch.testing.assert_close(gx_c, gx, rtol=1e-10, atol=1e-10 * float(gx.abs().max()))
    torch.testing.assert_close(gc_c, gc, rtol=1e-10, atol=1e-10 * float(gc.abs().max()))


def test_the_checkpointed_graph_holds_the_segment_starts_and_the_backward_runs_every_step_again():
    filt, real, x0 = moving_obstacle_filter(), make_system("unicycle", u=0.7), starts(4)
    calls = [0]

    def policy(y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        calls[0] += 1
        return filt.filter(y, t).u

    held = {}
    for mode in (True, "checkpoint"):
        calls[0] = 0
        xg = x0.clone().requires_grad_(True)
        traj = simulate(real, policy, xg, 0.2, 60, differentiable=mode)
        held[mode], forward = saved_bytes(traj.x, traj.min_h), calls[0]
        grad, = torch.autograd.grad(loss_of(traj), xg)
        assert forward == 60 and calls[0] == (60 if mode is True else 120), mode  # each step once more
        assert torch.isfinite(grad).all() and grad.abs().max() > 0
    # the checkpointed graph holds each segment's first state and min h (float64), nothing of its steps; the full
    # graph every step's filter, RK4 and barrier (with the generated VJP: 60 kB here, the autodiff filter's 200 kB)
    segments = -(-60 // segment_length(60))
    assert held["checkpoint"] == segments * 8 * (x0.numel() + x0.shape[0]), held
    assert held[True] > 20 * held["checkpoint"], held


def test_gradients_reach_the_weights_a_policy_closes_over_and_a_goal_stops_the_rollout_inside_a_segment():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 1, dtype=torch.float64)
    raw = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)
    real, x0 = make_system("unicycle", u=0.7), starts(3)
    goal = BoxGoal((-0.9, -0.3), 0.3)
    grads, trajs = {}, {}
    for mode in (True, "checkpoint"):
        gain = torch.nn.functional.softplus(raw)  # computed before the rollout: its history goes back to raw

        def policy(y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return torch.tanh(gain * net(y) + 0.01 * torch.randn(y.shape[0], 1, dtype=y.dtype))

        torch.manual_seed(1)  # the same draws in both runs: the checkpointed one replays them in its backward
        traj = simulate(real, policy, x0, 0.2, 30, goal=goal, stop_on_goal=True, differentiable=mode)
        trajs[mode] = traj
        grads[mode] = torch.autograd.grad((traj.x[:, -1, :2] - GOAL).norm(dim=1).sum(), [raw, *net.parameters()])
    steps = trajs[True].steps
    assert steps.min() < 30 and bool(trajs[True].reached_goal.any())  # a state stopped partway
    assert torch.equal(trajs["checkpoint"].steps, steps) and torch.equal(trajs["checkpoint"].x, trajs[True].x)
    for got, want in zip(grads["checkpoint"], grads[True]):
        assert want.abs().max() > 1e-6
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10 * float(want.abs().max()))


def test_short_rollouts_are_one_segment():
    for steps in (0, 1, 2):
        full, gx, gc = gradients(True, steps, starts(2))
        ckpt, gx_c, gc_c = gradients("checkpoint", steps, starts(2))
        assert ckpt.x.shape == full.x.shape == (2, steps + 1, 3)
        torch.testing.assert_close(gx_c, gx, rtol=1e-10, atol=0.0)


@pytest.mark.parametrize("bad", ["yes", "Checkpoint", 1, 0.0, None, [True]])
def test_a_differentiable_that_is_not_true_false_or_checkpoint_is_a_named_error(bad):
    filt, real = moving_obstacle_filter(), make_system("unicycle", u=0.7)
    with pytest.raises(ConfigError, match=r"differentiable must be False .*True .*'checkpoint'.*got "):
        simulate(real, filt, starts(2), 0.2, 5, differentiable=bad)
    with pytest.raises(ConfigError, match=r"simulate_plant: differentiable must be"):
        simulate_plant(ModelPlant(real), filt, starts(2), 0.2, 5, differentiable=bad)


def test_a_plant_with_state_of_its_own_is_refused_for_checkpointing():
    real = make_system("unicycle", u=0.7)
    noisy = MeasurementNoise(ModelPlant(real), 0.01)
    with pytest.raises(ConfigError, match=r"differentiable='checkpoint'.*ModelPlant.*use differentiable=True"):
        simulate_plant(noisy, moving_obstacle_filter(), starts(2), 0.2, 5, differentiable="checkpoint")
    traj = simulate_plant(ModelPlant(real), moving_obstacle_filter(), starts(2), 0.2, 5, differentiable="checkpoint")
    assert traj.x.shape == (2, 6, 3)


def main(steps: int = 200, batch: int = 50, modes: tuple = (True, "checkpoint")) -> None:
    """Print, per variant, the bytes its graph holds after the forward pass, its forward and backward CPU times and
    the process's peak resident memory so far, on a ``steps``-step rollout of ``batch`` starts."""
    import resource

    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(1)
    x0 = torch.cat([-2.5 + torch.rand(batch, 2, generator=g, dtype=torch.float64),
                    torch.full((batch, 1), 0.785, dtype=torch.float64)], 1)  # experiment 3's start box
    for mode in modes:
        filt, real = moving_obstacle_filter(), make_system("unicycle", u=0.7)
        center = torch.tensor([-2.0, 0.0], dtype=torch.float64, requires_grad=True)
        filt.update({"moving-circle.center": center})
        xg = x0.clone().requires_grad_(True)
        start = time.process_time()
        traj = simulate(real, filt, xg, 0.2, steps, differentiable=mode)
        forward = time.process_time() - start
        held = saved_bytes(traj.x, traj.min_h)
        start = time.process_time()
        grad_x, grad_c = torch.autograd.grad(loss_of(traj), (xg, center))
        backward = time.process_time() - start
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"differentiable={mode!r:13} B={batch} steps={steps}: graph holds {held / 2**20:8.3f} MiB, "
              f"forward {forward:.2f} s, backward {backward:.2f} s CPU, peak RSS {peak:.0f} MiB; "
              f"d loss/d center = {grad_c.tolist()}")


if __name__ == "__main__":  # python tests/test_checkpointed_rollout.py [steps] [batch] [True|checkpoint]
    import sys

    args = sys.argv[1:]
    main(*(int(a) for a in args[:2]), *([(args[2] == "True" or args[2],)] if len(args) > 2 else []))
