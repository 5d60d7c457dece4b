"""Checkpoints of trained residuals: weights, standardization, margin and the config to rebuild them.

A checkpoint is a plain dict of tensors, strings and numbers, written atomically with
``torch.save`` (with the mode the umask gives, as the results) and read with ``torch.load(weights_only=True)`` (no pickled code). It records the
nominal system (name and parameters) and the barrier (name and repr) each residual was trained
for; loading it for another system or barrier is refused.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from hocbf.barrier import Barrier
from hocbf.output_path import umask
from hocbf.chain import HOCBF
from hocbf.errors import CheckpointError
from hocbf.system import System

from .features import Features, StateFeatures
from .history import HistoryResidual
from .mlp import DTYPES, MLPResidual
from .trust import LearningWarning

FORMAT = "hocbf.residuals"
VERSION = 1
#: what every residual's config holds (`MLPResidual.config`)
CONFIG_KEYS = ("relative_degree", "control_dim", "in_dim", "orders", "hidden", "activation", "dtype")
#: the config's counts: each an integer >= 1 where present (``history``/``state_dim`` only in a history residual)
COUNT_KEYS = ("relative_degree", "control_dim", "in_dim", "members", "history", "state_dim")
#: the facts of ``meta`` that `load_residuals` checks against the system and the barrier it is given
SYSTEM_FACTS, BARRIER_FACTS = ("system", "params"), ("barrier", "barrier_repr")
#: how to come by a checkpoint that carries them
RETRAIN = ("retrain (hocbf train, hocbf.learning.fit_log) or save a residual made by MLPResidual.for_hocbf with "
           "hocbf.learning.save_residuals: both record the system and barrier it is for")


def save_residuals(path: str | os.PathLike, residuals: Sequence[MLPResidual],
                   extra: dict[str, Any] | None = None) -> Path:
    """Write ``residuals`` (one per barrier) to ``path`` atomically; ``extra``: JSON-able notes (e.g. the config)."""
    path = Path(path)
    entries = []
    for model in residuals:
        if not isinstance(model, MLPResidual):
            raise CheckpointError(f"save_residuals saves MLPResidual models, got {type(model).__name__}")
        state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        entries.append({"config": json.dumps(model.config()), "state_dict": state})
    payload = {"format": FORMAT, "version": VERSION, "entries": entries, "extra": json.dumps(extra or {})}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.chmod(tmp, 0o666 & ~umask())  # mkstemp makes 0600: give the file the mode open() would (as results)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def save_residual(path: str | os.PathLike, residual: MLPResidual, extra: dict[str, Any] | None = None) -> Path:
    """`save_residuals` for one residual."""
    return save_residuals(path, [residual], extra)


def read_checkpoint(path: str | os.PathLike) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The entries (``config`` dict, ``state_dict``) and the ``extra`` notes of a checkpoint, checked."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, foreign pickle, unsafe globals: all unreadable for us
        raise CheckpointError(f"{path} is not a readable hocbf checkpoint (truncated, or not written by "
                              f"hocbf.learning.save_residuals): {type(exc).__name__}: {str(exc)[:200]}") from exc
    if not isinstance(payload, dict) or not isinstance(payload.get("format"), str) or payload["format"] != FORMAT:
        raise CheckpointError(f"{path} is not a hocbf residual checkpoint (no format {FORMAT!r} marker)")
    version = payload.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {version!r}; this hocbf reads {VERSION}")
    if not isinstance(payload.get("entries"), list) or not all(isinstance(e, dict) for e in payload["entries"]):
        raise CheckpointError(f"{path} is a damaged hocbf checkpoint: its entries are not a list of residuals")
    try:
        entries = [{"config": json.loads(e["config"]), "state_dict": e["state_dict"]} for e in payload["entries"]]
        extra = json.loads(payload.get("extra", "{}"))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path} is a damaged hocbf checkpoint: {exc}") from exc
    for i, entry in enumerate(entries):
        cfg = entry["config"]
        missing = [k for k in CONFIG_KEYS if k not in cfg] if isinstance(cfg, dict) else list(CONFIG_KEYS)
        if missing or not all(cfg.get(k) is None or isinstance(cfg[k], dict) for k in ("meta", "features")):
            problem = f"missing {missing}" if missing else "meta or features not a table"
            raise CheckpointError(f"{path} is a damaged hocbf checkpoint: residual {i} has a malformed config "
                                  f"({problem})")
        if not isinstance(cfg.get("meta"), dict):  # hocbf writes it in every checkpoint, a hand-made model's too
            raise CheckpointError(f"{path} residual {i} has no meta in its config (the system and barrier it was "
                                  "trained for), so it cannot be checked against the HOCBF it is loaded for; "
                                  f"refusing it: {RETRAIN}")
        _check_config(path, i, cfg)
        _check_size(path, i, cfg, entry["state_dict"])
    return entries, extra


def _count(value: object) -> bool:
    """Whether ``value`` is an integer >= 1 (``True`` is not a count)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def _check_config(path: Path, i: int, cfg: dict[str, Any]) -> None:
    """Refuse counts that are not integers >= 1 (``"2"``, ``2.5``, ``true``, ``0``), ``hidden`` that is not a
    list of them, and an ``orders`` other than ``"all"``/``"top"``: by field, value and the type expected."""
    for key in COUNT_KEYS:
        if key in ("members", "history", "state_dim") and cfg.get(key) is None and (
                key != "state_dim" or not cfg.get("history")):
            continue  # absent where optional: one network (before ensembles), no history
        value = cfg.get(key)
        if not _count(value):
            raise CheckpointError(f"{path} is a damaged hocbf checkpoint: residual {i} has {key} = {value!r} "
                                  f"({type(value).__name__}); it must be an integer >= 1")
    hidden = cfg["hidden"]
    if not isinstance(hidden, list) or not all(_count(w) for w in hidden):
        raise CheckpointError(f"{path} is a damaged hocbf checkpoint: residual {i} has hidden = {hidden!r}; it must "
                              "be a list of layer widths, each an integer >= 1")
    dtype = cfg.get("dtype")
    if not isinstance(dtype, str) or dtype not in DTYPES:
        raise CheckpointError(f"{path} is a damaged hocbf checkpoint: residual {i} has dtype = {dtype!r}; it must "
                              f"be one of {sorted(DTYPES)}")
    if cfg["orders"] not in ("all", "top"):
        raise CheckpointError(f"{path} is a damaged hocbf checkpoint: residual {i} has orders = {cfg['orders']!r}; "
                              "it must be 'all' or 'top'")
    state_dim = cfg["meta"].get("state_dim")
    if state_dim is not None and not _count(state_dim):
        raise CheckpointError(f"{path} is a damaged hocbf checkpoint: residual {i} has meta.state_dim = "
                              f"{state_dim!r} ({type(state_dim).__name__}); it must be an integer >= 1")


def _check_size(path: Path, i: int, cfg: dict[str, Any], state: Any) -> None:
    """Refuse a config (checked by `_check_config`) that implies more bytes of weights and buffers than the
    checkpoint stores: every one is in its state dict, so a larger network is a damaged config (``hidden =
    [1e5, 1e5]`` asked for 40 GB); checked before any allocation."""
    if not isinstance(state, dict):
        return  # not a state dict: load_state_dict names it
    members, m = cfg.get("members") or 1, cfg["control_dim"]
    n_delta = cfg["relative_degree"] if cfg["orders"] == "all" else 1
    widths = [cfg["in_dim"], *cfg["hidden"], n_delta + m]
    params = members * sum((a + 1) * b for a, b in zip(widths[:-1], widths[1:]))
    buffers = 2 * cfg["in_dim"] + 2 * n_delta + m + 1 + (n_delta + m + 3 if members > 1 else 0)  # float64
    itemsize = torch.empty((), dtype=DTYPES[cfg["dtype"]]).element_size()
    implied = params * itemsize + buffers * 8
    stored = sum(v.numel() * v.element_size() for v in state.values() if isinstance(v, torch.Tensor))
    if implied > stored:
        raise CheckpointError(
            f"{path} is a damaged hocbf checkpoint: residual {i}'s config (in_dim = {cfg['in_dim']}, hidden = "
            f"{cfg['hidden']}, members = {members}, {n_delta + m} outputs, {cfg['dtype']}) implies {params:,} "
            f"weights, {_size(implied)} with its buffers, but the checkpoint stores {_size(stored)} of tensors; a "
            f"checkpoint holds every weight, so its config is corrupt (refused before allocating it): {RETRAIN}")


def _size(n: int) -> str:
    """``n`` bytes, readable: ``"7.5 KB"``, ``"40.0 GB"``."""
    for unit in ("bytes", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"  # pragma: no cover


def _check_target(path: Path, i: int, meta: dict[str, Any], system: System | None, barrier: Barrier | None) -> None:
    """Refuse a residual trained for another system or barrier than those given, or whose ``meta`` lacks the
    facts to tell (a model saved without `MLPResidual.for_hocbf`, or an edited checkpoint): no check is skipped."""
    lacking = [k for k in SYSTEM_FACTS if system is not None and meta.get(k) is None] + [
        k for k in BARRIER_FACTS if barrier is not None and meta.get(k) is None]
    if lacking:
        target = " and ".join(w for w, keys in (("system", SYSTEM_FACTS), ("barrier", BARRIER_FACTS))
                              if set(keys) & set(lacking))
        raise CheckpointError(f"{path} residual {i}: its meta lacks {lacking}, so it cannot be checked against "
                              f"the {target} it is loaded for; refusing it: {RETRAIN}")
    if system is not None:
        if meta["system"] != system.name or meta.get("params") != system.params:
            raise CheckpointError(
                f"{path} residual {i} was trained for system {meta['system']} with {meta.get('params')}, not "
                f"{system.name} with {system.params}: the remainder is relative to that nominal model; retrain")
        if meta.get("state_dim") not in (None, system.state_dim):
            raise CheckpointError(f"{path} residual {i} expects state_dim {meta['state_dim']}, {system.name} has "
                                  f"{system.state_dim}")
    if barrier is not None:
        if meta["barrier"] != barrier.name or meta.get("barrier_repr") != repr(barrier):
            raise CheckpointError(f"{path} residual {i} was trained for barrier {meta.get('barrier_repr')}, not "
                                  f"{barrier!r}; retrain for this barrier")


#: buffers that divide or scale: a zero or negative one is a damaged checkpoint
POSITIVE_BUFFERS = ("in_std", "out_scale")


def _check_values(path: Path, i: int, state: dict[str, Any], cfg: dict[str, Any]) -> None:
    """Refuse weights or buffers that are NaN/inf, a negative margin (it would switch the filter off), a
    non-positive scale, and a malformed ``use_margin``, ``margin_calibration`` or ``training_rows``."""
    for name, value in state.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise CheckpointError(f"{path} residual {i}: {name} holds NaN/inf; refusing a damaged model")
    margin = state.get("margin")
    if isinstance(margin, torch.Tensor) and margin.numel() == 1 and float(margin) < 0:
        raise CheckpointError(f"{path} residual {i}: margin = {float(margin):.6g} < 0 would loosen the HOCBF "
                              "constraint (a margin only tightens it: a >= 0 calibrated value); refusing it")
    for name in POSITIVE_BUFFERS:
        value = state.get(name)
        if isinstance(value, torch.Tensor) and value.is_floating_point() and bool((value <= 0).any()):
            raise CheckpointError(f"{path} residual {i}: {name} must be > 0, got {value.tolist()}")
    if not isinstance(cfg.get("use_margin", True), bool):
        raise CheckpointError(f"{path} residual {i}: use_margin must be true or false, got {cfg['use_margin']!r}")
    cal = cfg.get("margin_calibration")
    if cal is not None and not (isinstance(cal, dict) and all(
            isinstance(cal.get(k), (int, float)) and not isinstance(cal.get(k), bool) and math.isfinite(cal[k])
            for k in ("margin", "n", "nominal", "achieved"))):
        raise CheckpointError(f"{path} residual {i}: margin_calibration must be a table with finite margin, n, "
                              f"nominal and achieved, got {cal!r}")
    rows = cfg.get("training_rows")
    if rows is not None and (isinstance(rows, bool) or not isinstance(rows, int) or rows < 0):
        raise CheckpointError(f"{path} residual {i}: training_rows must be a count, got {rows!r}")


def _check_outputs(path: Path, i: int, model: MLPResidual, n: int) -> None:
    """Refuse a model whose remainder is NaN/inf at ``x = 0`` or seeded unit-scale states (absurd scales)."""
    x = torch.cat([torch.zeros(1, n, dtype=torch.float64),
                   torch.randn(16, n, generator=torch.Generator().manual_seed(0), dtype=torch.float64)])
    with torch.no_grad():
        rem = model(x, torch.zeros(len(x), dtype=torch.float64))
    for name in ("delta", "sigma", "margin"):
        value = getattr(rem, name)
        if value is not None and not bool(torch.isfinite(value).all()):
            raise CheckpointError(f"{path} residual {i}: its {name} is NaN/inf on unit-scale states (a damaged "
                                  "weight or standardization); refusing it")


def load_residuals(path: str | os.PathLike, cbfs: HOCBF | Sequence[HOCBF] | None = None, *,
                   system: System | None = None, barriers: Sequence[Barrier] | None = None,
                   features: Sequence[Features | None] | None = None) -> list[MLPResidual]:
    """The residuals saved at ``path``, checked against ``cbfs`` (or ``system`` and ``barriers``).

    Custom (non-default) ``features`` are code, not data: pass them again, one per residual.
    """
    path = Path(path)
    entries, _ = read_checkpoint(path)
    if cbfs is not None:
        cbfs = [cbfs] if isinstance(cbfs, HOCBF) else list(cbfs)
        system = system or cbfs[0].system
        barriers = [c.barrier for c in cbfs]
    if barriers is not None and len(barriers) != len(entries):
        raise CheckpointError(f"{path} holds {len(entries)} residual(s), but {len(barriers)} barrier(s) were given")
    out = []
    for i, entry in enumerate(entries):
        cfg = entry["config"]
        meta = cfg["meta"]  # a dict: read_checkpoint refuses a config without one
        barrier = barriers[i] if barriers is not None else None
        _check_target(path, i, meta, system, barrier)
        if cbfs is not None and cfg["relative_degree"] != cbfs[i].relative_degree:
            raise CheckpointError(f"{path} residual {i} has relative degree {cfg['relative_degree']}, the HOCBF "
                                  f"{cbfs[i].relative_degree}")
        feats = features[i] if features is not None else None
        try:
            if feats is None and cfg.get("features") is not None:
                feats = StateFeatures.from_spec(cfg["features"], barrier)
            past = {"history": cfg["history"], "state_dim": cfg["state_dim"]} if cfg.get("history") else {}
            model = (HistoryResidual if past else MLPResidual)(
                cfg["relative_degree"], cfg["control_dim"], cfg["in_dim"], features=feats, orders=cfg["orders"],
                hidden=cfg["hidden"], activation=cfg["activation"], dtype=cfg["dtype"], meta=meta,
                members=cfg.get("members", 1), **past)
            model.load_state_dict(entry["state_dict"])
            _check_values(path, i, entry["state_dict"], cfg)
            n = system.state_dim if system is not None else meta.get("state_dim")
            if isinstance(n, int):  # a config at odds with its weights fails here, not later
                _check_outputs(path, i, model, n)
        except CheckpointError:
            raise
        except (IndexError, KeyError, RuntimeError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{path} residual {i} does not match its own config: {exc}") from exc
        if "members" not in cfg:
            warnings.warn(f"{path} residual {i} is a single-network checkpoint (written before ensembles): it loads "
                          "as one network with a constant margin; it lacks the ensemble's spread, so its margin does "
                          "not adapt to the state and it cannot fall back to the nominal row off its data. Retrain "
                          "(TrainConfig.ensemble) for those", LearningWarning, stacklevel=2)
        model.use_margin = cfg.get("use_margin", True)
        model.requires_grad_(False)  # trained: a constant of the filter (as fit_residual leaves it)
        model.margin_calibration, model.training_rows = cfg.get("margin_calibration"), cfg.get("training_rows")
        out.append(model)
    return out


def load_residual(path: str | os.PathLike, cbf: HOCBF | None = None, **kwargs: Any) -> MLPResidual:
    """The single residual saved at ``path`` (see `load_residuals`)."""
    models = load_residuals(path, cbf, **kwargs)
    if len(models) != 1:
        raise CheckpointError(f"{path} holds {len(models)} residuals; use load_residuals")
    return models[0]
