"""`train_residuals`: Algorithm 1 of the paper in rounds — roll out, measure, fit, repeat.

Each round rolls a batch of real-system trajectories out under the filter with the current
residuals (plus exploration noise on the nominal control), differentiates ``h`` along them,
appends the rows to the replay buffer and fits one residual per barrier on the whole buffer.
A held-out set of trajectories measures the RMSE and calibrates the margin.
"""
from __future__ import annotations

import contextlib
import dataclasses
import importlib
import logging
import math
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from hocbf.chain import HOCBF
from hocbf.errors import ConfigError
from hocbf.plant import Plant, simulate_plant
from hocbf.safety_filter import SafetyFilter
from hocbf.simulate import simulate
from hocbf.system import System

from .buffer import ReplayBuffer
from .config import TrainConfig
from .ensemble import FLOOR, TRUST_FACTOR, TRUST_QUANTILE
from .exploration import ExplorationNoise, input_scale
from .margin import margin_calibration
from .history import HistoryResidual
from .mlp import MLPResidual
from .noise import barrier_noise, declared_noise
from .targets import differentiate
from .trust import Finding, model_checks, model_findings


@dataclass
class TrainResult:
    """What a training returns: one residual per barrier (margin set when ``config.margin`` is on),
    the replay ``buffer``, wall ``seconds``, per-barrier held-out ``rmse`` of ``h^(r)`` (``"learned"``
    and ``"nominal"`` against the measured targets, and ``"rows"``), the applied ``margins``, the
    held-out ``calibration`` trajectory ids, and per barrier the margin's ``coverage``
    (`Calibration.to_dict`: held-out ``n``, ``nominal`` and ``achieved`` coverage, the ``exceeded`` fraction of
    held-out rows; ``None`` when the margin is off); ``windows`` per barrier the differentiation half-width of each
    round (chosen from the noise level with ``diff_window = "auto"``) and ``noise_std`` the noise std of ``h`` it
    used (declared by the plant, or estimated; NaN with a fixed window)."""

    residuals: list[MLPResidual]
    buffer: ReplayBuffer
    seconds: float
    rmse: list[dict[str, float]]
    margins: list[float]
    config: TrainConfig = field(default_factory=TrainConfig)
    calibration: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    coverage: list[dict[str, Any] | None] = field(default_factory=list)
    windows: list[list[int]] = field(default_factory=list)
    noise_std: list[float] = field(default_factory=list)
    trust: list[dict[str, float]] = field(default_factory=list)

    def findings(self) -> list[Finding]:
        """The failed trust checks of the held-out rows, per barrier (`hocbf.learning.trust`)."""
        names = [str(m.meta.get("barrier", f"barrier {i}")) for i, m in enumerate(self.residuals)]
        return [f for name, checks in zip(names, self.trust) for f in model_findings(checks, name)]

    @property
    def residual_rmse(self) -> float:
        """The learned held-out ``h^(r)`` RMSE, averaged over barriers."""
        return float(np.mean([r["learned"] for r in self.rmse]))


@contextlib.contextmanager
def training_context(num_threads: int | None, quiet: bool = True) -> Iterator[None]:
    """Set torch's thread count and silence Lightning's banners for a block, then restore both (and determinism)."""
    importlib.import_module("lightning.pytorch")  # it configures its loggers on import: set their levels after

    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    loggers = [logging.getLogger(n) for n in ("lightning.pytorch", "lightning.fabric", "pytorch_lightning")]
    levels = [lg.level for lg in loggers]
    try:
        if num_threads is not None:
            torch.set_num_threads(int(num_threads))
        if quiet:
            for lg in loggers:
                lg.setLevel(logging.WARNING)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*does not have many workers.*")
            warnings.filterwarnings("ignore", message=".*number of training batches.*")
            warnings.filterwarnings("ignore", message=".*GPU available but not used.*")
            warnings.filterwarnings("ignore", message=".*treespec, LeafSpec.*")
            yield
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


def make_trainer(config: TrainConfig, epochs: int | None = None, validate: bool = False, **overrides: Any):
    """A Lightning ``Trainer`` for ``config``: no logger or checkpoints, deterministic, the configured devices."""
    import lightning as L

    settings: dict[str, Any] = dict(
        max_epochs=config.epochs if epochs is None else epochs, accelerator=config.accelerator,
        devices=config.devices, strategy=config.strategy, logger=False, enable_checkpointing=False,
        enable_progress_bar=config.progress, enable_model_summary=False, deterministic=True,
        num_sanity_val_steps=0, limit_val_batches=1.0 if validate else 0)
    settings.update(overrides)
    return L.Trainer(**settings)


def residual_targets(cbf: HOCBF, rows: dict[str, Tensor]) -> tuple[dict[str, Tensor], Tensor]:
    """The training columns (``x, t, u, u_lower, targets, nominal, gain``) and the measured-minus-nominal
    remainder ``(N, r)`` (the nominal gain times each order's paired control removed)."""
    from .datamodule import nominal_columns

    with torch.no_grad():
        nominal = nominal_columns(cbf.jet(rows["x"], rows["t"]))
    data = {k: rows[k] for k in ("x", "t", "u", "u_lower", "targets", "history") if k in rows} | nominal
    paired = torch.cat([data["u_lower"], data["u"][:, None]], dim=1)  # (N, r, m)
    residual = data["targets"] - data["nominal"] - (data["gain"][:, None] * paired).sum(-1)
    return data, residual


def fit_residual(model: MLPResidual, cbf: HOCBF, rows: dict[str, Tensor], config: TrainConfig, *,
                 standardize: bool = True, seed: int = 0) -> None:
    """Fit ``model`` on measured ``rows`` (``x, t, u, targets``) of ``cbf``'s barrier with Lightning; in place.

    ``config.epochs`` passes over the rows, or more to make ``config.min_steps`` optimizer steps. The fitted model
    is frozen (``requires_grad`` off: a constant of the filters it joins, which then run their generated code);
    ``model.requires_grad_(True)`` makes its weights differentiable again (`SafetyFilter.wants_grad`).
    """
    from .datamodule import ReplayDataModule
    from .lightning_module import ResidualLearner

    data, residual = residual_targets(cbf, rows)
    if standardize:
        model.set_standardization(data["x"], data["t"], data["u"], residual, data.get("history"), data["gain"])
    dm = ReplayDataModule(data, batch_size=config.batch_size, val_fraction=0.0, seed=seed)
    learner = ResidualLearner(model, lr=config.lr, weight_decay=config.weight_decay, min_lr_ratio=config.min_lr_ratio)
    batches = math.ceil(len(data["x"]) / config.batch_size)
    epochs = max(config.epochs, math.ceil(config.min_steps / batches))
    model.requires_grad_(True)
    with training_context(None, quiet=False):  # Lightning's deterministic=True is process-global: restored after
        make_trainer(config, epochs=epochs).fit(learner, datamodule=dm)
    model.cpu().requires_grad_(False)
    model.training_rows = int(len(data["x"]))


@torch.no_grad()
def heldout_rmse(cbf: HOCBF, model: MLPResidual, rows: dict[str, Tensor]) -> dict[str, float]:
    """RMSE of the learned and the nominal ``h^(r)`` against the measured targets on ``rows``."""
    from .lightning_module import corrected_derivatives

    data, _ = residual_targets(cbf, rows)
    learned = corrected_derivatives(model, data)[:, -1]
    nominal = data["nominal"][:, -1] + (data["gain"] * data["u"]).sum(-1)
    target = data["targets"][:, -1]
    rms = lambda e: float(e.pow(2).mean().sqrt())  # noqa: E731
    return {"learned": rms(learned - target), "nominal": rms(nominal - target), "rows": int(len(target))}


def new_residual(cbf: HOCBF, config: TrainConfig, seed: int) -> MLPResidual:
    """A fresh `MLPResidual` for ``cbf`` (a `HistoryResidual` with ``config.history > 0``), initialized from
    ``seed`` (the global RNG is left alone)."""
    settings = dict(orders=config.orders, hidden=member_widths(config.hidden, config.ensemble),
                    activation=config.activation, dtype=config.dtype, members=config.ensemble)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if config.history > 0:
            return HistoryResidual.for_hocbf(cbf, history=config.history, **settings)
        return MLPResidual.for_hocbf(cbf, **settings)


def member_widths(hidden: Sequence[int], members: int) -> tuple[int, ...]:
    """Each ensemble member's hidden widths: ``hidden / √K`` (at least 8), so that ``K`` members hold about the
    parameters, and cost about the time, of the one network ``hidden`` describes (2×200 → 5 × 2×89)."""
    if members == 1:
        return tuple(hidden)
    return tuple(max(8, round(w / math.sqrt(members))) for w in hidden)


@torch.no_grad()
def set_trust_level(model: MLPResidual, rows: dict[str, Tensor]) -> None:
    """An ensemble's spread floor and trust level from its training ``rows``: the floor is `FLOOR` × their
    median spread, the level `TRUST_FACTOR` × their `TRUST_QUANTILE` quantile (one network has neither)."""
    if model.members == 1 or len(rows["x"]) == 0:
        return
    model.spread_floor.fill_(0.0)
    raw = model.uncertainty(rows["x"], rows["t"], rows.get("history"))
    model.spread_floor.fill_(FLOOR * float(raw.median()) + 1e-12 * float(model.out_scale.abs().max()))
    model.trust_level.fill_(TRUST_FACTOR * float(torch.quantile(raw + model.spread_floor, TRUST_QUANTILE)))


def kept_steps(h: Tensor, steps: Tensor, depth: Tensor) -> Tensor:
    """The steps of each training rollout worth learning from: ``(B,)``, up to its first sample where some
    barrier is deeper in its unsafe set than the starts are inside their safe one (``h_i < −depth_i``,
    ``h: (B, T+1, q)``, ``depth: (q,)``). Past it the run has got away: a quadrotor falling through
    the floor spins and drops for metres, rows whose scales would swamp the ones near the boundary."""
    deep = (h < -depth.to(h)).any(-1)  # (B, T+1)
    first = torch.where(deep.any(1), deep.int().argmax(1), torch.full_like(steps, h.shape[1]))
    return torch.minimum(steps, first.to(steps))


def split_counts(total: int, parts: int) -> list[int]:
    """``total`` as ``parts`` near-equal counts (the larger first)."""
    base, extra = divmod(total, parts)
    return [base + (i < extra) for i in range(parts)]


def finish(cbfs: Sequence[HOCBF], models: list[MLPResidual], buffer: ReplayBuffer, calib: np.ndarray,
           config: TrainConfig) -> tuple[list[dict[str, float]], list[float]]:
    """Held-out RMSE per barrier and the calibrated margins, set on the models (0 when ``margin="off"``).

    Each model keeps its margin's `Calibration` as ``model.margin_calibration`` (a dict, saved in checkpoints).
    """
    rmse, margins = [], []
    for i, (cbf, model) in enumerate(zip(cbfs, models)):
        rows = buffer.rows(i, calib)
        if len(rows["x"]) == 0:
            raise ConfigError(f"no held-out rows for barrier {i} ({cbf.barrier.name}): the calibration trajectories "
                              "were too short to differentiate; raise steps or calib_fraction")
        rmse.append(heldout_rmse(cbf, model, rows))
        eps, model.margin_calibration = 0.0, None
        if model.members > 1:
            model.kappa.fill_(0.0)
        if config.margin == "conformal" and model.members > 1 and config.margin_kappa is not None:
            model.kappa.fill_(float(config.margin_kappa))  # κ given: no calibration, the spread still adapts
            eps = float(config.margin_kappa * model.trust_level)
        elif config.margin == "conformal":
            cal = margin_calibration(cbf, model.without_margin(), rows, config.margin_quantile, config.margin_near,
                                     config.margin_scope, config.margin_policy)
            eps, model.margin_calibration = cal.margin, cal.to_dict()
            if model.members > 1:
                model.kappa.fill_(cal.kappa)  # the margin is κ·s(x); ``eps`` its typical size near the boundary
        if model.members == 1:
            model.margin.fill_(eps)
        model.use_margin = True
        margins.append(eps)
    return rmse, margins


def _fast(filt: SafetyFilter) -> dict[str, bool]:
    """The filter's ``fast`` (generated-code) setting, where the core has one."""
    return {"fast": True} if getattr(filt, "fast", False) else {}


def train_residuals(real: System | Plant, nominal_filter: SafetyFilter, sample_starts: Callable[[int, torch.Generator], Tensor],
                    config: TrainConfig | None = None, goal: Callable[[Tensor], Tensor] | None = None,
                    t0: float = 0.0) -> TrainResult:
    """Learn one residual per barrier of ``nominal_filter`` from rollouts of ``real`` (paper Algorithm 1, in rounds).

    ``sample_starts(n, generator) → (n, state_dim)`` draws start states; ``goal(x) → (B,)`` bool
    stops a rollout once reached. Deterministic under ``config.seed``.
    """
    config = config or TrainConfig()
    if real.state_dim != nominal_filter.system.state_dim or real.control_dim != nominal_filter.system.control_dim:
        raise ConfigError(f"the real system {real!r} and the filter's nominal {nominal_filter.system!r} differ in "
                          "state or control dimension")
    start = time.perf_counter()
    cbfs, diff = nominal_filter.cbfs, config.differentiator()
    counts = split_counts(config.trajectories, config.rounds)
    state_noise = declared_noise(real) if diff.auto else None
    windows: list[list[int]] = [[] for _ in cbfs]
    sigmas = [math.nan] * len(cbfs)
    with training_context(config.num_threads, quiet=not config.progress):
        starts_gen = torch.Generator().manual_seed(config.seed)
        noise_gen = torch.Generator().manual_seed(config.seed + 1)
        models = [new_residual(cbf, config, config.seed + 1000 * (i + 1)) for i, cbf in enumerate(cbfs)]
        buffer = ReplayBuffer(config.capacity, config.seed)
        n_calib = min(config.trajectories - 1, max(1, math.ceil(config.calib_fraction * config.trajectories)))
        calib = np.sort(np.random.default_rng(config.seed).permutation(config.trajectories)[:n_calib])
        fitted = [False] * len(cbfs)
        depth: list[Tensor] = []  # per barrier, the median |h| at the first round's starts
        scale = input_scale(nominal_filter.system)  # exploration in each input's units

        def collect(n: int, residuals: list | None) -> np.ndarray:
            """Roll ``n`` trajectories out under the nominal filter with ``residuals`` (no margin) and the
            exploration noise, differentiate them and store them; their ids."""
            explore = ExplorationNoise(nominal_filter.controller, config.exploration_std, noise_gen, scale)
            filt = SafetyFilter(nominal_filter.system, cbfs, explore, nominal_filter.solver, residuals,
                                **_fast(nominal_filter))
            x0 = sample_starts(n, starts_gen)
            with torch.no_grad():
                if isinstance(real, Plant):  # learn from what a robot measures: its noisy, delayed states
                    traj = simulate_plant(real, filt, x0, config.dt, config.steps, t0=t0, goal=goal,
                                          stop_on_goal=goal is not None, check_start=False).measured()
                else:
                    traj = simulate(real, filt, x0, config.dt, config.steps, t0=t0, goal=goal,
                                    stop_on_goal=goal is not None, check_start=False)
            if traj.h is not None and traj.h.shape[-1] == len(cbfs):
                if not depth:
                    depth.append(traj.h[:, 0].abs().median(0).values.clamp(min=1e-12))
                traj = dataclasses.replace(traj, steps=kept_steps(traj.h, traj.steps, depth[0]))
            ids = buffer.new_trajectory_ids(n)
            for i, cbf in enumerate(cbfs):
                sigma = None if state_noise is None else barrier_noise(cbf.barrier, traj.x, traj.t, traj.steps,
                                                                       state_noise)
                targets = differentiate(traj.h[..., i].numpy(), traj.t.numpy(), traj.u.numpy(), traj.steps.numpy(),
                                        cbf.relative_degree, diff, noise_std=sigma)
                windows[i].append(targets.window)
                sigmas[i] = targets.noise_std
                buffer.add_trajectory(traj, targets, i, ids, history=config.history)
            return ids

        for k, n in enumerate(counts):
            collect(n, None if k == 0 else [m.without_margin() for m in models])
            train_ids = np.setdiff1d(buffer.trajectory_ids(), calib)
            for i, (cbf, model) in enumerate(zip(cbfs, models)):
                rows = buffer.rows(i, train_ids)
                if len(rows["x"]) == 0:
                    continue  # every rollout so far is held out or too short; the next round has data
                fit_residual(model, cbf, rows, config, standardize=not fitted[i], seed=config.seed + k)
                set_trust_level(model, rows)
                fitted[i] = True
        if not all(fitted):
            bad = [cbf.barrier.name for cbf, ok in zip(cbfs, fitted) if not ok]
            raise ConfigError(f"no training rows for {bad}: every rollout was too short to differentiate "
                              f"(fewer than {2 * diff.reach(max(c.relative_degree for c in cbfs)) + 1} samples)")
        if config.calib_rollouts > 0 and config.margin == "conformal":
            # the margin's held-out runs: fresh rollouts under the final filter, exchangeable with each other
            calib = collect(config.calib_rollouts, [m.without_margin() for m in models])
        rmse, margins = finish(cbfs, models, buffer, calib, config)
        trust = [model_checks(cbf, m, buffer.rows(i, calib)) for i, (cbf, m) in enumerate(zip(cbfs, models))]
    return TrainResult(models, buffer, time.perf_counter() - start, rmse, margins, config, calib,
                       [m.margin_calibration for m in models], windows, sigmas, trust)
