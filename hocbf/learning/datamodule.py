"""`ReplayDataModule`: seeded train/validation batches of measured rows (a buffer's ``rows`` or plain tensors)."""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import lightning as L
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import BatchSampler, DataLoader, Dataset, RandomSampler, SequentialSampler

from hocbf.errors import ConfigError, ShapeError

if TYPE_CHECKING:
    from hocbf.jet import Jet


class TensorDictDataset(Dataset):
    """Rows of equally long tensors; indexing with a list of indices gives a batch dict."""

    def __init__(self, data: Mapping[str, Tensor]) -> None:
        lengths = {k: len(v) for k, v in data.items()}
        if len(set(lengths.values())) > 1:
            raise ShapeError(f"every column needs the same number of rows, got {lengths}")
        self.data = dict(data)
        self.n = next(iter(lengths.values())) if lengths else 0

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, idx) -> dict[str, Tensor]:
        return {k: v[idx] for k, v in self.data.items()}

    def __getitems__(self, idx: list[int]) -> dict[str, Tensor]:
        index = torch.as_tensor(idx)
        return {k: v[index] for k, v in self.data.items()}


def _batch(batch: Any) -> Any:
    return batch


def nominal_columns(jet: Jet) -> dict[str, Tensor]:
    """``nominal: (N, r)`` (``ĥ^(1..r−1)`` and the drift of ``ĥ^(r)``) and ``gain: (N, m)`` from a jet."""
    return {"nominal": torch.cat([jet.values[:, 1:], jet.drift[:, None]], dim=1), "gain": jet.gain}


class ReplayDataModule(L.LightningDataModule):
    """Train/validation loaders over rows ``x, t, u, targets`` (+ ``nominal, gain, u_lower``), split by seed.

    Args:
        data: columns of equal length (at least ``x``, ``u``, ``targets``; see `ResidualLearner`).
        batch_size: rows per training batch.
        val_fraction: the fraction held out for validation (0: none).
        seed: seeds the split and the shuffling.
        groups: ``(N,)`` ids (e.g. trajectories) split whole, so validation rows come from unseen runs.
        val_batch_size: rows per validation batch.
    """

    def __init__(self, data: Mapping[str, Tensor], batch_size: int = 256, val_fraction: float = 0.2, seed: int = 0,
                 groups: Tensor | np.ndarray | Sequence[int] | None = None, val_batch_size: int = 8192) -> None:
        super().__init__()
        missing = [k for k in ("x", "u", "targets") if k not in data]
        if missing:
            raise ConfigError(f"ReplayDataModule data needs columns {missing} (it has {sorted(data)})")
        if not (0 <= val_fraction < 1):
            raise ConfigError(f"val_fraction must be in [0, 1), got {val_fraction}")
        if int(batch_size) != batch_size or batch_size < 1:
            raise ConfigError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        self.data = {k: torch.as_tensor(v) for k, v in data.items()}
        self.n = len(self.data["x"])
        if self.n == 0:
            raise ConfigError("ReplayDataModule got no rows: collect or load data first")
        self.batch_size, self.val_batch_size = int(batch_size), int(val_batch_size)
        self.val_fraction, self.seed = float(val_fraction), int(seed)
        self.groups = None if groups is None else np.asarray(groups)
        self.train_set: TensorDictDataset | None = None
        self.val_set: TensorDictDataset | None = None

    def split(self) -> tuple[np.ndarray, np.ndarray]:
        """Row indices ``(train, val)``; whole groups go to validation when ``groups`` is set."""
        rng = np.random.default_rng(self.seed)
        if self.val_fraction == 0:
            return np.arange(self.n), np.zeros(0, dtype=np.int64)
        if self.groups is not None:
            ids = np.unique(self.groups)
            if len(ids) >= 2:
                k = min(len(ids) - 1, max(1, math.ceil(self.val_fraction * len(ids))))
                val_ids = rng.permutation(ids)[:k]
                is_val = np.isin(self.groups, val_ids)
                return np.nonzero(~is_val)[0], np.nonzero(is_val)[0]
        perm = rng.permutation(self.n)
        k = min(self.n - 1, max(1, math.ceil(self.val_fraction * self.n)))
        return np.sort(perm[k:]), np.sort(perm[:k])

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        train, val = self.split()
        self.train_set = TensorDictDataset({k: v[train] for k, v in self.data.items()})
        self.val_set = TensorDictDataset({k: v[val] for k, v in self.data.items()}) if len(val) else None

    def train_dataloader(self) -> DataLoader:
        self.setup()
        gen = torch.Generator().manual_seed(self.seed)
        sampler = BatchSampler(RandomSampler(self.train_set, generator=gen), self.batch_size, drop_last=False)
        return DataLoader(self.train_set, batch_sampler=sampler, collate_fn=_batch)

    def val_dataloader(self) -> DataLoader | list:
        self.setup()
        if self.val_set is None:
            return []
        sampler = BatchSampler(SequentialSampler(self.val_set), self.val_batch_size, drop_last=False)
        return DataLoader(self.val_set, batch_sampler=sampler, collate_fn=_batch)
