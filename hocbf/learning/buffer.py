"""`ReplayBuffer`: measured rows ``(x, t, u, targets)`` per barrier, sampled uniformly (paper Algorithm 1)."""
from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from hocbf.errors import ConfigError, ShapeError

if TYPE_CHECKING:
    from hocbf.simulate import Trajectory

    from .targets import Targets

#: the columns every row has: state, time, paired controls, measured h^(1..r), h, barrier, trajectory
COLUMNS = ("x", "t", "u", "u_lower", "targets", "h", "barrier", "trajectory")
_INT_COLUMNS = ("barrier", "trajectory")
_ORDER_COLUMNS = ("targets", "u_lower")  # one entry per order: NaN-padded past a barrier's own r
_FORMAT = "hocbf.replay"


class ReplayBuffer:
    """A ring buffer of measured rows; once ``capacity`` is reached the oldest rows are overwritten.

    Columns: ``x: (N, n)``, ``t: (N,)``, ``u: (N, m)`` (the control paired with ``h^(r)``),
    ``u_lower: (N, r−1, m)`` (the controls the lower estimates picked up, see `Targets`),
    ``targets: (N, r)`` = ``h^(1) … h^(r)`` (both NaN-padded past a barrier's own ``r``),
    ``h: (N,)``, ``barrier: (N,)`` (index of the barrier in the filter), ``trajectory: (N,)`` (id), and with
    history features ``history: (N, k, n + m)`` (the last ``k`` measured states and inputs, `hocbf.learning.history`).

    Args:
        capacity: the most rows kept.
        seed: seeds `sample`.
    """

    def __init__(self, capacity: int = 1_000_000, seed: int = 0) -> None:
        if int(capacity) != capacity or capacity < 1:
            raise ConfigError(f"ReplayBuffer capacity must be an integer >= 1, got {capacity!r}")
        self.capacity, self.seed = int(capacity), int(seed)
        self._data: dict[str, np.ndarray] | None = None
        self._size = 0
        self._next = 0  # the slot the next row goes to
        self._rng = np.random.default_rng(self.seed)
        self._next_trajectory = 0

    def __len__(self) -> int:
        return self._size

    def __repr__(self) -> str:
        dims = "" if self._data is None else f", n={self._data['x'].shape[1]}, m={self._data['u'].shape[1]}"
        return f"ReplayBuffer({self._size}/{self.capacity} rows{dims})"

    @property
    def max_order(self) -> int:
        """The width of ``targets`` (the largest relative degree stored); 0 when empty."""
        return 0 if self._data is None else self._data["targets"].shape[1]

    def new_trajectory_ids(self, count: int) -> np.ndarray:
        """``count`` fresh trajectory ids ``(count,)``, never used before in this buffer."""
        ids = np.arange(self._next_trajectory, self._next_trajectory + count)
        self._next_trajectory += count
        return ids

    def add(self, x, t, u, targets, h, barrier, trajectory, u_lower=None, history=None) -> None:
        """Append rows: ``x: (N, n)``, ``t, h: (N,)``, ``u: (N, m)``, ``targets: (N, r)``,
        ``u_lower: (N, r−1, m)`` (default zeros), ``barrier, trajectory: (N,)`` or scalars, ``history:
        (N, k, n + m)`` (only in a buffer that holds histories: every row then has one)."""
        rows = {"x": _as_2d(x), "t": _as_1d(t), "u": _as_2d(u), "targets": _as_2d(targets), "h": _as_1d(h)}
        if history is not None:
            rows["history"] = _as_array(history)
        if self._data is not None and ("history" in self._data) != ("history" in rows):
            raise ShapeError("ReplayBuffer.add: every row of a buffer has a history, or none does "
                             f"(this buffer {'has' if 'history' in self._data else 'has no'} history column)")
        N, m = rows["u"].shape
        r = rows["targets"].shape[1]
        lower = np.zeros((N, r - 1, m)) if u_lower is None else _as_array(u_lower)
        if lower.shape != (N, r - 1, m):
            raise ShapeError(f"ReplayBuffer.add: u_lower has shape {lower.shape}, expected {(N, r - 1, m)}")
        rows["u_lower"] = lower
        rows["barrier"] = np.broadcast_to(np.asarray(barrier, dtype=np.int64), (N,))
        rows["trajectory"] = np.broadcast_to(np.asarray(trajectory, dtype=np.int64), (N,))
        for name, col in rows.items():
            if col.shape[0] != rows["x"].shape[0]:
                raise ShapeError(f"ReplayBuffer.add: column {name} has {col.shape[0]} rows, x has {rows['x'].shape[0]}")
        if N == 0:
            return
        self._allocate(rows)
        data = self._data
        assert data is not None
        for name in ("x", "u", "history"):
            if name in rows and rows[name].shape[1:] != data[name].shape[1:]:
                raise ShapeError(f"ReplayBuffer.add: {name} has {rows[name].shape[1]} columns, the buffer "
                                 f"{data[name].shape[1]}")
        for name in _ORDER_COLUMNS:  # NaN-pad the per-order columns to the widest relative degree
            width, have = rows[name].shape[1], data[name].shape[1]
            if width > have:
                pad = np.full((self.capacity, width - have, *data[name].shape[2:]), np.nan)
                data[name] = np.concatenate([data[name], pad], axis=1)
            elif width < have:
                pad = np.full((N, have - width, *rows[name].shape[2:]), np.nan)
                rows[name] = np.concatenate([rows[name], pad], axis=1)
        self._next_trajectory = max(self._next_trajectory, int(rows["trajectory"].max()) + 1)
        if N > self.capacity:  # only the newest rows fit
            rows = {k: v[N - self.capacity :] for k, v in rows.items()}
            N = self.capacity
        slots = (self._next + np.arange(N)) % self.capacity
        for name, col in rows.items():
            data[name][slots] = col
        self._next = int((self._next + N) % self.capacity)
        self._size = min(self.capacity, self._size + N)

    def add_trajectory(self, traj: Trajectory, targets: Targets, barrier: int = 0,
                       trajectory_ids: np.ndarray | None = None, history: int = 0) -> None:
        """Append the measured rows of one barrier of a rollout batch.

        ``targets`` come from `differentiate` on ``traj.h[..., barrier]``; ``trajectory_ids: (B,)``
        names each rollout of the batch (default: fresh ids); ``history > 0`` also stores each row's last
        ``history`` states and inputs (`hocbf.learning.history.history_rows`).
        """
        ids = self.new_trajectory_ids(traj.batch) if trajectory_ids is None else np.asarray(trajectory_ids)
        if ids.shape != (traj.batch,):
            raise ShapeError(f"trajectory_ids must have shape ({traj.batch},), got {ids.shape}")
        x = traj.x.detach().cpu().numpy()[targets.state, targets.step]
        t = traj.t.detach().cpu().numpy()[targets.step]
        past = None
        if history > 0:
            from .history import history_rows

            past = history_rows(traj.x.detach().cpu().numpy(), traj.u.detach().cpu().numpy(), targets.state,
                                targets.step, history)
        self.add(x, t, targets.u, targets.derivs, targets.h, barrier, ids[targets.state], targets.u_lower, past)

    def _allocate(self, rows: Mapping[str, np.ndarray]) -> None:
        if self._data is not None:
            return
        self._data = {}
        for name, col in rows.items():
            dtype = np.int64 if name in _INT_COLUMNS else np.float64
            self._data[name] = np.zeros((self.capacity, *col.shape[1:]), dtype=dtype)

    def _ordered(self) -> dict[str, np.ndarray]:
        """Every stored column, oldest row first."""
        if self._data is None:
            return {}
        start = self._next if self._size == self.capacity else 0
        order = (start + np.arange(self._size)) % self.capacity
        return {name: col[order] for name, col in self._data.items()}

    def rows(self, barrier: int | None = None, trajectories: np.ndarray | None = None) -> dict[str, Tensor]:
        """The rows (oldest first) of one barrier (its own ``r`` target columns) and/or some trajectory ids."""
        data = self._ordered()
        if not data:
            raise ConfigError("ReplayBuffer is empty: add rollouts (add_trajectory) or load a saved buffer first")
        keep = np.ones(self._size, dtype=bool)
        if barrier is not None:
            keep &= data["barrier"] == barrier
        if trajectories is not None:
            keep &= np.isin(data["trajectory"], trajectories)
        out = {name: torch.from_numpy(np.ascontiguousarray(col[keep])) for name, col in data.items()}
        if barrier is not None and keep.any():
            r = int((~torch.isnan(out["targets"])).all(0).sum())
            out["targets"], out["u_lower"] = out["targets"][:, :r], out["u_lower"][:, : r - 1]
        return out

    def sample(self, n: int) -> dict[str, Tensor]:
        """``n`` rows drawn uniformly (without replacement when ``n <= len``), seeded."""
        if self._size == 0:
            raise ConfigError("cannot sample from an empty ReplayBuffer")
        idx = self._rng.choice(self._size, size=n, replace=n > self._size)
        data = self._ordered()
        return {name: torch.from_numpy(np.ascontiguousarray(col[idx])) for name, col in data.items()}

    def trajectory_ids(self, barrier: int | None = None) -> np.ndarray:
        """The distinct trajectory ids stored ``(K,)``, ascending."""
        data = self._ordered()
        if not data:
            return np.zeros(0, dtype=np.int64)
        ids = data["trajectory"] if barrier is None else data["trajectory"][data["barrier"] == barrier]
        return np.unique(ids)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the buffer to ``.npz`` or ``.parquet`` (by the suffix), atomically; no pickle."""
        path = Path(path)
        data = self._ordered()
        meta = {"format": _FORMAT, "version": 1, "capacity": self.capacity, "seed": self.seed,
                "next_trajectory": self._next_trajectory,
                "shapes": {k: list(v.shape[1:]) for k, v in data.items()}}
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            if path.suffix == ".npz":
                with open(tmp, "wb") as fh:
                    np.savez(fh, __meta__=np.array(json.dumps(meta)), **data)
            elif path.suffix == ".parquet":
                import pyarrow as pa
                import pyarrow.parquet as pq

                columns = {}
                for name, col in data.items():
                    flat = col.reshape(len(col), -1)
                    if col.ndim == 1:
                        columns[name] = flat[:, 0]
                    else:
                        columns.update({f"{name}{j}": flat[:, j] for j in range(flat.shape[1])})
                table = pa.table(columns, metadata={"hocbf": json.dumps(meta)}) if columns else pa.table({})
                table = table.replace_schema_metadata({"hocbf": json.dumps(meta)})
                pq.write_table(table, tmp)
            else:
                raise ConfigError(f"ReplayBuffer.save: use a .npz or .parquet path, got {str(path)!r}")
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> ReplayBuffer:
        """Read a buffer written by `save` (``.npz`` or ``.parquet``)."""
        path = Path(path)
        try:
            if path.suffix == ".npz":
                with np.load(path, allow_pickle=False) as z:
                    meta = json.loads(str(z["__meta__"]))
                    data = {k: z[k] for k in z.files if k != "__meta__"}
            elif path.suffix == ".parquet":
                import pyarrow.parquet as pq

                table = pq.read_table(path)
                meta = json.loads(table.schema.metadata[b"hocbf"].decode())
                cols = {name: table.column(name).to_numpy() for name in table.column_names}
                data = {}
                for name, shape in meta["shapes"].items():
                    if not shape:
                        data[name] = cols[name]
                    else:
                        width = int(np.prod(shape))
                        data[name] = np.stack([cols[f"{name}{j}"] for j in range(width)], 1).reshape(-1, *shape)
            else:
                raise ConfigError(f"ReplayBuffer.load: use a .npz or .parquet path, got {str(path)!r}")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"{path} is not a readable hocbf replay buffer: {exc}") from exc
        if meta.get("format") != _FORMAT:
            raise ConfigError(f"{path} is not a hocbf replay buffer (format {meta.get('format')!r})")
        buf = cls(meta["capacity"], meta["seed"])
        if data:
            buf.add(**data)
        buf._next_trajectory = max(buf._next_trajectory, int(meta["next_trajectory"]))
        return buf


def _as_array(value) -> np.ndarray:
    arr = value.detach().cpu().numpy() if isinstance(value, Tensor) else np.asarray(value)
    return arr.astype(np.float64, copy=False)


def _as_2d(value) -> np.ndarray:
    arr = _as_array(value)
    return arr[:, None] if arr.ndim == 1 else arr


def _as_1d(value) -> np.ndarray:
    return _as_array(value).reshape(-1)
