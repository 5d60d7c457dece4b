"""Train a policy by backpropagation through the learned safety filter (issue 25, item 4b), on experiment 3.

The study (``studies/experiment3.toml``: the unicycle, the moving obstacle, ECBF ``K = [1, 6]``, the real robot's
wheel speed ``u = 0.7`` against the nominal 1.0) gives the learned filter, its method ``learned``: the nominal
model plus the remainder learned on the real robot with the study's ``[train]``, and its calibrated margin. A
small MLP policy ``π(x, t) → ω`` (``|ω| <= 1`` by a tanh) proposes the input, the learned filter makes it safe,
and the policy is trained by Adam on the gradient of a rollout of the real robot through the filter
(`hocbf.simulate` with ``differentiable``): the loss is the mean distance to the goal over the horizon plus a small
penalty on ``ω²``. It is evaluated like the study's methods: the study's evaluation starts, its horizon and its
definitions of safe (``min h >= 0``; within ``[evaluation] tolerance``) and of the goal (`hocbf.study.runner`).

    python studies/differentiable/train_through_filter.py                      # the full training, seed 0
    python studies/differentiable/train_through_filter.py --seed 1 --out runs/differentiable/seed1
    python studies/differentiable/train_through_filter.py --quick              # a few iterations (slow tests)

It writes ``result.json`` (settings, the loss per iteration, the rates, the times), ``trajectories.png`` (the
evaluation rollouts of the heading controller and of the trained policy, both through the learned filter),
``loss.png`` and the policy's weights ``policy.pt`` (``Policy.load_state_dict``) to ``--out`` (default
``runs/differentiable/train-through-filter``, ``-quick`` appended).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from hocbf import SafetyFilter, simulate
from hocbf.safety_filter import FilterResult
from hocbf.study import load_study
from hocbf.study.methods import ALL_ORDERS, METHODS
from hocbf.study.runner import _arrays, evaluation_starts, rollout, single_thread, summarize
from hocbf.study.scene import Scene, build_scene
from hocbf.study.training import Trained, train

STUDY = Path(__file__).resolve().parents[1] / "experiment3.toml"
OUT = Path("runs/differentiable/train-through-filter")


@dataclass(frozen=True)
class Settings:
    """The policy's training: ``iterations`` Adam steps of rate ``lr`` on ``batch`` starts from the study's
    sampler, each a rollout of ``horizon`` steps; ``effort`` weighs ``mean ω²`` in the loss; gradients clipped
    to norm ``clip``; ``hidden`` widths of the MLP; ``differentiable``: `hocbf.simulate`'s mode."""

    iterations: int = 60
    batch: int = 32
    horizon: int = 1000
    lr: float = 3e-3
    effort: float = 0.01
    clip: float = 1.0
    hidden: tuple[int, ...] = (32, 32)
    differentiable: bool | str = True
    validation: int = 8  # fixed starts on which the loss is measured before and after training
    fixed_starts: bool = False  # train on the validation starts every iteration (a deterministic descent)


#: the full training: the study's horizon (1000 steps, t = 200), the whole graph kept (32 starts x 1000 steps fit
#: in memory, and it is 1.7x faster than recomputing); --quick runs the checkpointed rollout, so that the slow
#: tests train through it
FULL = Settings()
QUICK = Settings(iterations=6, batch=4, horizon=100, lr=3e-4, validation=4, fixed_starts=True,
                 differentiable="checkpoint")


class Policy(nn.Module):
    """``ω = tanh(MLP(features(x), t / time_scale))``: ``(B, 3), (B,) → (B, 1)``, inside ``|ω| <= 1``.

    The features of the state ``(x, y, θ)`` are the position and ``cos θ, sin θ``, and the goal's position in the
    robot's frame (forward, left), lengths divided by ``scale``: a function of the state alone (the goal is fixed).
    """

    def __init__(self, hidden: Sequence[int], goal: Tensor, time_scale: float, scale: float = 3.0) -> None:
        super().__init__()
        widths = [7, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(widths, widths[1:]):
            layers += [nn.Linear(a, b, dtype=torch.float64), nn.Tanh()]
        last = nn.Linear(widths[-1], 1, dtype=torch.float64)
        nn.init.zeros_(last.weight), nn.init.zeros_(last.bias)  # ω = 0 at first: straight along the start heading
        self.net = nn.Sequential(*layers, last)
        self.register_buffer("goal", torch.as_tensor(goal, dtype=torch.float64).reshape(2))
        self.time_scale, self.scale = time_scale, scale

    def features(self, x: Tensor, t: Tensor) -> Tensor:
        """``(B, 7)``: ``x/s, y/s, cos θ, sin θ``, the goal ahead and to the left over ``s``, ``t / time_scale``."""
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        d = (self.goal.to(x) - x[:, :2]) / self.scale
        return torch.stack([x[:, 0] / self.scale, x[:, 1] / self.scale, c, s, c * d[:, 0] + s * d[:, 1],
                            c * d[:, 1] - s * d[:, 0], t / self.time_scale], 1)

    def forward(self, x: Tensor, t: Tensor) -> Tensor:
        return torch.tanh(self.net(self.features(x, t)))


class Shielded:
    """The policy's ω through ``safety``; `hocbf.simulate` counts its QP statuses (it has ``filter`` and ``cbfs``)."""

    def __init__(self, policy: Policy, safety: SafetyFilter) -> None:
        self.policy, self.safety = policy, safety
        self.cbfs, self.residuals = safety.cbfs, safety.residuals

    def filter(self, x: Tensor, t: Tensor) -> FilterResult:
        """The filter's result for the policy's proposal at ``x: (B, 3)``, ``t: (B,)``."""
        return self.safety.filter(x, t, u_nominal=self.policy(x, t))

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        return self.filter(x, t).u

    def check_start(self, x0: Tensor, t0: Tensor) -> None:
        self.safety.check_start(x0, t0)


def learned_filter(scene: Scene) -> tuple[SafetyFilter, Trained]:
    """The study's ``learned`` filter of ``scene`` (its residuals trained with ``[train]``, as `run_cell` does)."""
    torch.manual_seed(scene.config.seed)
    trained = train(scene, ALL_ORDERS)
    return METHODS["learned"].build(scene, trained.residuals), trained


def loss_of(traj: Any, goal: Tensor, effort: float) -> Tensor:
    """Mean distance of the position to ``goal: (2,)`` over the rollout's states, plus ``effort · mean u²``."""
    return (traj.x[:, :, :2] - goal).norm(dim=-1).mean() + effort * traj.u.square().mean()


def rollout_loss(scene: Scene, shielded: Shielded, x0: Tensor, settings: Settings,
                 differentiable: bool | str) -> Tensor:
    """`loss_of` a rollout of the real robot through the filter from ``x0: (B, 3)`` for ``settings.horizon``."""
    cfg = scene.config
    traj = simulate(scene.real, shielded, x0, cfg.integration.dt, settings.horizon, t0=cfg.integration.t0,
                    goal=scene.goal, stop_on_goal=True, check_start=False, differentiable=differentiable)
    return loss_of(traj, scene.goal.center.to(x0), settings.effort)


def train_policy(scene: Scene, safety: SafetyFilter, settings: Settings, seed: int,
                 progress: bool = False) -> tuple[Policy, dict[str, Any]]:
    """Adam on `rollout_loss` from fresh sampler starts each iteration (or the fixed ones: ``fixed_starts``); the
    loss on the fixed starts before and after."""
    cfg = scene.config
    torch.manual_seed(seed)
    policy = Policy(settings.hidden, scene.goal.center, cfg.integration.dt * cfg.integration.steps)
    shielded = Shielded(policy, safety)
    g = torch.Generator().manual_seed(seed)
    validation = scene.train_sampler(settings.validation, torch.Generator().manual_seed(10_000 + seed))
    optimizer = torch.optim.Adam(policy.parameters(), lr=settings.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, max(settings.iterations, 1))
    with torch.no_grad():
        initial = float(rollout_loss(scene, shielded, validation, settings, False))
    losses, norms, clipped, nonfinite = [], [], 0, 0
    start = time.process_time()
    for k in range(settings.iterations):
        x0 = validation if settings.fixed_starts else scene.train_sampler(settings.batch, g)
        loss = rollout_loss(scene, shielded, x0, settings, settings.differentiable)
        optimizer.zero_grad()
        loss.backward()
        norm = float(nn.utils.clip_grad_norm_(policy.parameters(), settings.clip))
        if not math.isfinite(norm):  # a NaN gradient is skipped (and counted), never applied
            nonfinite += 1
            continue
        clipped += norm > settings.clip
        optimizer.step()
        schedule.step()
        losses.append(float(loss.detach()))
        norms.append(norm)
        if progress:
            print(f"iteration {k + 1}/{settings.iterations}: loss {losses[-1]:.4f}, gradient norm {norm:.3g} "
                  f"({time.process_time() - start:.0f} s CPU)", file=sys.stderr, flush=True)
    seconds = time.process_time() - start
    with torch.no_grad():
        final = float(rollout_loss(scene, shielded, validation, settings, False))
    return policy, {"losses": losses, "grad_norms": norms, "clipped_steps": int(clipped),
                    "nonfinite_steps": nonfinite, "initial_loss": initial, "final_loss": final,
                    "train_cpu_seconds": seconds}


def evaluate(scene: Scene, name: str, policy: Any, trained: Trained | None) -> tuple[dict[str, Any], dict]:
    """The study's row of ``policy`` on its evaluation starts and horizon (`hocbf.study.runner.summarize`)."""
    x0 = evaluation_starts(scene)
    start = time.perf_counter()
    traj = rollout(scene, policy, x0)
    row = summarize(scene, "learned", traj, trained, time.perf_counter() - start)
    row["method"] = name
    return row, _arrays(traj)


def plot(scene: Scene, arrays: dict[str, dict], path: Path) -> list[Path]:
    """The evaluation rollouts, one panel per policy, over the obstacle at the study's ``[plot] times``."""
    from hocbf.study.plots import plot_trajectories

    config = dataclasses.replace(scene.config, name=f"{scene.config.name}, through the learned filter",
                                 evaluation=scene.config.evaluation.model_copy(update={"methods": tuple(arrays)}))
    return plot_trajectories(config, scene.cell, arrays, path, formats=("png",))


def plot_loss(history: dict[str, Any], settings: Settings, path: Path) -> Path:
    """The loss of each iteration's batch (before its update), and of the fixed starts before and after training."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hocbf.study import style

    losses = history["losses"]
    batch = "the validation starts" if settings.fixed_starts else f"{settings.batch} fresh sampler starts"
    with style.figure_style():
        fig, ax = plt.subplots(figsize=(5.6, 3.4), layout="constrained")
        ax.plot(np.arange(len(losses)), losses, color=style.SAFE, lw=1.2, label=f"training batch ({batch})")
        ax.plot([0, len(losses)], [history["initial_loss"], history["final_loss"]], "o", color=style.UNSAFE, ms=5,
                label=f"{settings.validation} fixed validation starts: before, after")
        ax.set_xlabel("Adam updates made before the rollout")
        ax.set_ylabel(f"mean ‖p − goal‖ (m) + {settings.effort:g}·mean ω²")
        graph = "checkpointed graph" if settings.differentiable == "checkpoint" else "whole graph"
        ax.set_title(f"through the learned filter: {settings.horizon}-step rollouts, {graph}")
        ax.legend(frameon=False)
        fig.savefig(path)
        plt.close(fig)
    return path


def run(out: Path, quick: bool = False, seed: int = 0, study: Path = STUDY, progress: bool = False,
        **changes: Any) -> dict[str, Any]:
    """Train the learned filter and the policy (`Settings` ``changes`` over `FULL` or `QUICK`), evaluate both
    policies through the filter, write the results."""
    settings = dataclasses.replace(QUICK if quick else FULL, **changes)
    config = load_study(study, quick)
    out.mkdir(parents=True, exist_ok=True)
    with single_thread():
        scene = build_scene(config, config.cells[0])
        wall, cpu = time.perf_counter(), time.process_time()
        safety, trained = learned_filter(scene)
        residual_seconds, residual_cpu = time.perf_counter() - wall, time.process_time() - cpu
        wall = time.perf_counter()
        policy, history = train_policy(scene, safety, settings, seed, progress)
        policy_wall = time.perf_counter() - wall
        policy.requires_grad_(False)
        heading, heading_arrays = evaluate(scene, "heading controller", safety, trained)
        trained_row, policy_arrays = evaluate(scene, "trained policy", Shielded(policy, safety), trained)
    rows = {"heading controller + learned filter": heading, "trained policy + learned filter": trained_row}
    keep = ("trajectories", "unsafe", "safe_rate", "safe_rate_tol", "goal_rate", "min_h", "median_min_h",
            "qp_infeasible", "mean_steps", "eval_seconds")
    result = {
        "study": str(study), "quick": quick, "seed": seed, "settings": dataclasses.asdict(settings),
        "residual_train_seconds": residual_seconds, "residual_train_cpu_seconds": residual_cpu,
        "policy_train_wall_seconds": policy_wall,
        **history,
        "evaluation": {name: {k: _plain(row[k]) for k in keep} for name, row in rows.items()},
        "evaluation_tolerance": config.evaluation.tolerance,
        "torch_threads": 1, "torch": torch.__version__,
    }
    (out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    torch.save(policy.state_dict(), out / "policy.pt")
    arrays = {f"heading (goal {heading['goal_rate']:.0%})": heading_arrays,
              f"trained policy (goal {trained_row['goal_rate']:.0%})": policy_arrays}
    plot(scene, arrays, out / "trajectories")
    plot_loss(history, settings, out / "loss.png")
    return result


def _plain(value: Any) -> Any:
    """A JSON number (numpy and torch scalars as floats or ints)."""
    return value.item() if hasattr(value, "item") else value


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """The command line: ``[--quick] [--seed N] [--out DIR]``; prints the rates and where the files are."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a few iterations on a short horizon (slow tests)")
    parser.add_argument("--seed", type=int, default=0, help="the policy's seed (initial weights, starts)")
    parser.add_argument("--out", type=Path, default=None, help=f"output folder (default {OUT}, -quick appended)")
    for name in ("iterations", "batch", "horizon"):
        parser.add_argument(f"--{name}", type=int, default=None, help=f"override Settings.{name}")
    parser.add_argument("--lr", type=float, default=None, help="override Settings.lr")
    parser.add_argument("--differentiable", choices=("true", "checkpoint"), default=None,
                        help="hocbf.simulate's mode: the whole graph, or segments of about sqrt(horizon) steps "
                             "recomputed in the backward pass")
    args = parser.parse_args(argv)
    changes = {k: getattr(args, k) for k in ("iterations", "batch", "horizon", "lr") if getattr(args, k) is not None}
    if args.differentiable is not None:
        changes["differentiable"] = True if args.differentiable == "true" else "checkpoint"
    out = args.out or OUT.with_name(OUT.name + ("-quick" if args.quick else ""))
    result = run(out, args.quick, args.seed, progress=not args.quick, **changes)
    for name, row in result["evaluation"].items():
        print(f"{name}: safe {row['safe_rate']:.0%} (tol {row['safe_rate_tol']:.0%}), goal {row['goal_rate']:.0%}, "
              f"min h {row['min_h']:+.3g}")
    print(f"loss on the validation starts {result['initial_loss']:.4f} -> {result['final_loss']:.4f}; policy "
          f"training {result['train_cpu_seconds']:.0f} s CPU; written to {out}")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
