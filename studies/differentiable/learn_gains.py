"""Learn the HOCBF gains end to end through the differentiable filter (issue 25, BarrierNet-style).

Experiment 3 (the moving obstacle, the real robot slower than the model: u = 0.7): its learned filter
(nominal model + learned remainder + calibrated margin, the study's ``learned`` method) with the ECBF gains
``K`` as a tensor run-time parameter (``HOCBF.exponential(..., K=tensor)``, ``"moving-circle.K"``). ``K =
softplus(θ)`` (positive, so Hurwitz for relative degree 2) is trained by backpropagation through
differentiable rollouts of the real robot, the filter in the loop, to reach the goal sooner with less detour,
subject to staying safe: the loss is the mean distance to the goal over the horizon plus a penalty on
``h < 0``. The learned gains are then scored against the hand-picked ``K = [1, 6]`` on the study's evaluation
starts: safe rate, goal rate, time to goal and min h.

    python studies/differentiable/learn_gains.py [--quick] [--seed 0] [--out runs/differentiable/learn-gains]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

from hocbf import HOCBF, SafetyFilter, simulate
from hocbf.study.config import load_study
from hocbf.study.methods import METHODS
from hocbf.study.runner import evaluation_starts, single_thread
from hocbf.study.scene import Scene, build_scene
from hocbf.study.training import train

STUDY = Path(__file__).resolve().parents[1] / "experiment3.toml"
#: the hand-picked gains of the paper's experiment 3
HAND_PICKED = (1.0, 6.0)


def inverse_softplus(value: torch.Tensor) -> torch.Tensor:
    """``θ`` with ``softplus(θ) = value`` (``value > 0``)."""
    return value + torch.log(-torch.expm1(-value))


def gain_filter(scene: Scene, residuals, K: torch.Tensor) -> SafetyFilter:
    """The study's learned filter (with its margin), its ECBF gains the tensor ``K: (2,)`` (a run-time parameter)."""
    cbf = HOCBF.exponential(scene.barriers[0], scene.nominal, K)
    base = METHODS["learned"].build(scene, residuals)
    return SafetyFilter(scene.nominal, [cbf], scene.controller, base.solver, base.residuals,
                        fast=scene.config.solver.fast)


def loss_of(scene: Scene, filt: SafetyFilter, x0: torch.Tensor, steps: int, safety_weight: float
            ) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean distance to the goal over a differentiable rollout of ``steps`` plus ``safety_weight`` × the mean
    squared violation ``relu(−h)²``; and its parts."""
    cfg = scene.config
    traj = simulate(scene.real, filt, x0, cfg.integration.dt, steps, t0=cfg.integration.t0, barriers=scene.barriers,
                    check_start=False, differentiable=True)
    goal = torch.tensor(cfg.goal.center, dtype=torch.float64)
    distance = (traj.x[:, :, :2] - goal).norm(dim=-1).mean()
    violation = torch.relu(-traj.h).square().mean() if traj.h is not None else torch.zeros((), dtype=torch.float64)
    loss = distance + safety_weight * violation
    return loss, {"distance": float(distance.detach()), "violation": float(violation.detach()),
                  "min_h": float(traj.h.detach().min()) if traj.h is not None else math.nan}


def score(scene: Scene, filt: SafetyFilter, x0: torch.Tensor) -> dict[str, float]:
    """The study's rollout from the evaluation starts: safe and goal rates, time to goal, min h."""
    cfg = scene.config
    with torch.no_grad():
        traj = simulate(scene.real, filt, x0, cfg.integration.dt, cfg.integration.steps, t0=cfg.integration.t0,
                        barriers=scene.barriers, goal=scene.goal,
                        stop_on_goal=cfg.integration.stop_on_goal and scene.goal is not None,
                        tol=cfg.evaluation.tolerance, check_start=False)
    reached = traj.reached_goal
    goal_time = traj.steps[reached].double() * cfg.integration.dt
    return {"safe_rate": float((traj.min_h >= 0).double().mean()),
            "safe_rate_tol": float(traj.safe_within(cfg.evaluation.tolerance).double().mean()),
            "goal_rate": float(reached.double().mean()),
            "goal_time_mean": float(goal_time.mean()) if len(goal_time) else math.nan,
            "min_h": float(traj.min_h.min()), "qp_infeasible": int((traj.infeasible > 0).sum()),
            "trajectories": traj.batch}, traj


def main(argv: list[str] | None = None) -> dict:
    """Train the residual, learn the gains, score both gains; write the JSON and the figure to ``--out``."""
    with single_thread():  # batches of 16 states: torch's threads only contend (20x slower on 2 busy cores)
        return _main(argv)


def _main(argv: list[str] | None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a smoke run: the study's [quick] settings, few steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=None, help="gradient steps (default 30, quick 3)")
    parser.add_argument("--horizon", type=int, default=None, help="rollout steps per loss (default 700, quick 150)")
    parser.add_argument("--batch", type=int, default=32, help="training starts (one fixed batch)")
    parser.add_argument("--init", type=float, nargs=2, default=HAND_PICKED, metavar=("K0", "K1"),
                        help="the gains learning starts from (default: the hand-picked ones)")
    parser.add_argument("--lr", type=float, default=0.05, help="the first step on θ (normalized gradient)")
    parser.add_argument("--safety-weight", type=float, default=100.0)
    parser.add_argument("--out", type=Path, default=Path("runs/differentiable/learn-gains"))
    args = parser.parse_args(argv)
    iterations = args.iterations if args.iterations is not None else (3 if args.quick else 30)
    horizon = args.horizon if args.horizon is not None else (150 if args.quick else 700)
    torch.manual_seed(args.seed)
    config = load_study(STUDY, quick=args.quick)
    scene = build_scene(config, config.cells[0])
    start = time.perf_counter()
    trained = train(scene, METHODS["learned"].training)
    train_seconds = time.perf_counter() - start
    if min(args.init) <= 0:
        parser.error(f"--init gains must be > 0 (Hurwitz), got {args.init}")
    theta = inverse_softplus(torch.tensor(args.init, dtype=torch.float64))
    filt = gain_filter(scene, trained.residuals, torch.nn.functional.softplus(theta))
    generator = torch.Generator().manual_seed(args.seed)
    history = []
    start = time.perf_counter()
    x0 = scene.train_sampler(args.batch, generator)  # one fixed training batch: the loss is deterministic
    best, step = None, args.lr
    for it in range(iterations):
        leaf = theta.clone().requires_grad_(True)
        gains = torch.nn.functional.softplus(leaf)
        filt.update({"moving-circle.K": gains})  # the filter reads the tensor, with its graph to θ
        loss, parts = loss_of(scene, filt, x0, horizon, args.safety_weight)
        grad, = torch.autograd.grad(loss, leaf)
        history.append({"iteration": it, "loss": float(loss.detach()), "K": gains.detach().tolist(), "step": step,
                        **parts})
        # the loss jumps where a rollout switches sides of the moving obstacle (a gradient cannot see it): a step
        # that raised the loss is undone and halved, an accepted one grows
        if best is None or history[-1]["loss"] < best["loss"]:
            best, best_theta, best_grad = history[-1], leaf.detach(), grad
            step *= 1.5 if it else 1.0
        else:
            step *= 0.5
        theta = best_theta - step * best_grad / best_grad.norm().clamp_min(1e-300)
        print(f"[{it + 1}/{iterations}] loss {history[-1]['loss']:.4f} K {[round(k, 3) for k in history[-1]['K']]}"
              f" min h {parts['min_h']:.3g}", file=sys.stderr)
    learn_seconds = time.perf_counter() - start
    learned_K = torch.tensor(best["K"], dtype=torch.float64)
    x0 = evaluation_starts(scene)
    results, trajectories = {}, {}
    compared = [("hand-picked", torch.tensor(HAND_PICKED, dtype=torch.float64))]
    if tuple(args.init) != HAND_PICKED:
        compared.append(("initial", torch.tensor(args.init, dtype=torch.float64)))
    for name, gains in (*compared, ("learned", learned_K)):
        filt.update({"moving-circle.K": gains})
        results[name], trajectories[name] = score(scene, filt, x0)
        results[name]["K"] = gains.tolist()
    report = {"study": str(STUDY.name), "quick": args.quick, "seed": args.seed, "init": list(args.init),
              "iterations": iterations,
              "horizon": horizon, "batch": args.batch, "train_residual_seconds": train_seconds,
              "learn_gains_seconds": learn_seconds, "best_iteration": best["iteration"], "history": history, "results": results}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "learn-gains.json").write_text(json.dumps(report, indent=2) + "\n")
    plot(scene, trajectories, results, history, args.out / "learn-gains.png")
    print(json.dumps(results, indent=2))
    return report


def plot(scene: Scene, trajectories: dict, results: dict, history: list[dict], path: Path) -> None:
    """The evaluation rollouts of each gains (the obstacle at a few times) and the learning curve."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    cfg = scene.config
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True, width_ratios=(1.5, 1))
    colors = {"hand-picked": "tab:blue", "initial": "tab:gray", "learned": "tab:orange"}
    ax = axes[0]
    for name, traj in trajectories.items():
        K = ", ".join(f"{k:.2f}" for k in results[name]["K"])
        row = results[name]
        when = f" in {row['goal_time_mean']:.0f} s" if row["goal_rate"] > 0 else ""
        for i in range(traj.batch):
            n = int(traj.steps[i]) + 1
            ax.plot(traj.x[i, :n, 0], traj.x[i, :n, 1], color=colors[name], lw=0.7, alpha=0.55,
                    label=f"{name} K = [{K}]: goal {row['goal_rate']:.0%}{when}, min h {row['min_h']:.3f}"
                    if i == 0 else None)
    bar = scene.barriers[0]
    times = [t for t in (cfg.plot.times if cfg.plot is not None and cfg.plot.times else (0.0,)) if t in (0.0, 50.0, 100.0)]
    for t in times or [0.0]:
        center = (torch.as_tensor(bar.center) + t * torch.as_tensor(bar.velocity)).tolist()
        ax.add_patch(plt.Circle(center, float(bar.radius), fill=False, color="k", lw=0.9, alpha=0.6))
        ax.annotate(f"obstacle, t = {t:g} s", (center[0], center[1] + float(bar.radius) + 0.12), ha="center",
                    fontsize=7)
    goal, half = cfg.goal.center, cfg.goal.half_width
    ax.add_patch(plt.Rectangle((goal[0] - half, goal[1] - half), 2 * half, 2 * half, color="tab:green", alpha=0.5,
                               label="goal"))
    if cfg.plot is not None and cfg.plot.xlim is not None:
        ax.set_xlim(*cfg.plot.xlim)
        ax.set_ylim(*cfg.plot.ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(f"experiment 3, real robot (u = 0.7), learned filter: {trajectories['learned'].batch} evaluation starts")
    ax.legend(fontsize=7, loc="lower right")
    ax = axes[1]
    best, accepted, rejected = [], [], []
    for h in history:
        (accepted if not best or h["loss"] < best[-1] else rejected).append((h["iteration"], h["loss"]))
        best.append(min(h["loss"], best[-1]) if best else h["loss"])
    ax.plot([h["iteration"] for h in history], best, color="k", lw=1.2, label="least loss so far")
    ax.plot(*zip(*accepted), "o", color="tab:orange", ms=4, label="accepted step")
    if rejected:
        ax.plot(*zip(*rejected), "x", color="tab:red", ms=5, label="rejected step (the loss rose: step halved)")
    ax.set_xlabel("gradient step")
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_ylabel("training loss: mean distance to goal + violation penalty")
    ax.set_title("learning K on one fixed batch of training starts")
    ax.legend(fontsize=7, loc="upper right")
    fig.savefig(path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    main()
