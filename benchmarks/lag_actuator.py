"""A lagged plant (τ = 0.6 s) filtered two ways: the plain model with `history` features, and `with_actuator`.

Experiment 3's scene (moving obstacle, `K = [1, 6]`, real wheel speed `u = 0.7` against the model's 1.0, or
`--real-u 1.0`: the lag the only error) on the model plant behind the `lag` wrapper (`ActuatorLag`, τ = 0.6).
Methods, each trained on the same plant:

- (a) the plain model (state `(x, y, θ)`): `nominal`, `learned` (no history), `learned-h2` (`history = 2`);
- (b) `with_actuator(unicycle, 0.6)` (state `(x, y, θ, ω_a)`, the actuator state measured by `ObservedLag`, the same
  lag recursion): `nominal`, `learned` (the remainder of `h'''`), `learned-nomargin`, and `oracle`
  (with_actuator of the real model: the continuous lag, where the plant holds each step's `ω_a`).

    python benchmarks/lag_actuator.py [--seeds 0 1 2] [--starts 30] [--steps 600] [--real-u 0.7]
        [--diff-method central] [--models plain with_actuator] [--json out.json]

Prints one row per (model, method, seed): unsafe / starts, min h (worst and median), goal rate, QP-infeasible rollouts,
and the held-out RMSE of the learned top derivative. docs/plants.md reports it.
"""
from __future__ import annotations

import argparse
import json
import time
import warnings

import torch

import hocbf
from hocbf import HOCBF, BoxGoal, SafetyFilter, with_actuator
from hocbf.learning import TrainConfig, train_residuals
from hocbf.plant import ActuatorLag, ModelPlant, simulate_plant
from hocbf.plant.observed_lag import ObservedLag

TAU, DT, TOL = 0.6, 0.2, 0.01
GOAL = BoxGoal((2.5, 2.5), 0.25)


def starts(n: int, gen: torch.Generator) -> torch.Tensor:
    """Experiment 3's start box, heading to the goal (± 0.1)."""
    p = -2.5 + torch.rand(n, 2, generator=gen, dtype=torch.float64)
    heading = torch.atan2(2.5 - p[:, 1:], 2.5 - p[:, :1]) + 0.1 * torch.randn(n, 1, generator=gen, dtype=torch.float64)
    return torch.cat([p, heading], 1)


def scene(actuator: bool, real_u: float):
    nominal = hocbf.make_system("unicycle", r=0.1, L=0.1, u=1.0, control_bounds=((-1.0,), (1.0,)))
    real = nominal.with_params(u=real_u)
    barrier = hocbf.make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.0), radius=0.5)
    cbf = HOCBF.exponential(barrier, nominal, K=[1.0, 6.0])
    ctrl = hocbf.make_controller("go-to-goal", system=nominal, goal=(2.5, 2.5), k=0.5)
    if not actuator:
        return nominal, real, cbf, ctrl, lambda: ActuatorLag(ModelPlant(real), TAU), starts
    aug = with_actuator(nominal, TAU)
    return (aug, aug.with_params(u=real_u), aug.lift(cbf), aug.lift(ctrl), lambda: ObservedLag(ModelPlant(real), TAU),
            lambda n, gen: aug.lift(starts(n, gen)))


def run(actuator: bool, seed: int, n_starts: int, steps: int, trajectories: int, real_u: float,
        diff_method: str = "central") -> list[dict]:
    nominal, real, cbf, ctrl, plant, draw = scene(actuator, real_u)
    filt = SafetyFilter(nominal, [cbf], ctrl, solver="closed-form", fast=True)
    x0 = draw(n_starts, torch.Generator().manual_seed(1000 + 0))  # the same evaluation starts in every run
    variants = [(0, "learned")] if actuator else [(0, "learned"), (2, "learned-h2")]
    policies = {"nominal": (filt, None)}
    for history, name in variants:
        cfg = TrainConfig(trajectories=trajectories, rounds=2, steps=300, hidden=(64, 64), history=history,
                          seed=seed, margin_policy="warn", diff_method=diff_method)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = train_residuals(plant(), filt, draw, cfg, goal=GOAL)
        info = {"rmse": res.rmse[0]["learned"], "rmse_nominal": res.rmse[0]["nominal"],
                "train_s": time.perf_counter() - t0}
        policies[name] = (filt.with_residuals(res.residuals), info)
        if actuator:
            policies["learned-nomargin"] = (filt.with_residuals([m.without_margin() for m in res.residuals]), info)
    if actuator:
        policies["oracle"] = (SafetyFilter(real, [HOCBF.exponential(cbf.barrier, real, cbf.K)], ctrl,
                                           solver="closed-form", fast=True), None)
    rows = []
    for name, (policy, info) in policies.items():
        t0 = time.perf_counter()
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the fast path's fallback for the order-3 time-varying chain
            traj = simulate_plant(plant(), policy, x0.clone(), DT, steps, goal=GOAL, stop_on_goal=True)
        mh = traj.min_h
        rows.append({"model": "with_actuator" if actuator else "plain", "method": name, "seed": seed,
                     "unsafe": int((mh < 0).sum()), "unsafe_tol": int((mh < -TOL).sum()), "starts": n_starts,
                     "min_h": float(mh.min()),
                     "median_min_h": float(mh.median()), "goal_rate": float(traj.reached_goal.double().mean()),
                     "qp_infeasible": int((traj.infeasible > 0).sum()), "eval_s": time.perf_counter() - t0,
                     "min_h_per_start": mh.tolist(), **(info or {})})
        if name in ("nominal", "oracle") and seed != SEEDS[0]:
            rows.pop()  # the same in every seed
    return rows


SEEDS: list[int] = [0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--starts", type=int, default=30)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--trajectories", type=int, default=20)
    ap.add_argument("--real-u", type=float, default=0.7, help="the real wheel speed (1.0: the lag is the only error)")
    ap.add_argument("--diff-method", default="central", help="how the training targets are differentiated")
    ap.add_argument("--models", nargs="+", default=["plain", "with_actuator"])
    ap.add_argument("--json")
    args = ap.parse_args()
    SEEDS[:] = args.seeds
    torch.set_num_threads(1)
    rows = []
    print("| model | method | seed | unsafe / starts | unsafe (tol 0.01) | min h | median min h | goal rate "
          "| QP-infeasible rollouts | held-out RMSE (nominal) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for seed in args.seeds:
        for actuator in [m == "with_actuator" for m in args.models]:
            for row in run(actuator, seed, args.starts, args.steps, args.trajectories, args.real_u,
                           args.diff_method):
                rows.append(row)
                rmse = f"{row['rmse']:.3g} ({row['rmse_nominal']:.3g})" if "rmse" in row else "-"
                print(f"| {row['model']} | {row['method']} | {row['seed']} | {row['unsafe']} / {row['starts']} "
                      f"| {row['unsafe_tol']} "
                      f"| {row['min_h']:+.3g} | {row['median_min_h']:+.3g} | {row['goal_rate']:.0%} "
                      f"| {row['qp_infeasible']} | {rmse} |", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
