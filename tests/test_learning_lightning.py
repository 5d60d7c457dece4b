"""ResidualLearner and ReplayDataModule used alone: a user's own DataModule and model, then plain tensors."""
from __future__ import annotations

import lightning as L
import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from hocbf.learning import ReplayDataModule, ResidualLearner
from hocbf.learning.trainer import training_context


class UserData(L.LightningDataModule):
    """Someone else's data: y'' = a(x) + b(x)·u with a = sin x₀, b = 1 + x₁², measured with no nominal model."""

    def setup(self, stage=None):
        gen = torch.Generator().manual_seed(0)
        x = torch.rand(2048, 2, generator=gen) * 2 - 1
        u = torch.randn(2048, 1, generator=gen)
        top = torch.sin(x[:, 0]) + (1 + x[:, 1] ** 2) * u[:, 0]
        self.data = Rows(x, u, torch.stack([torch.zeros(2048), top], 1))

    def train_dataloader(self):
        return DataLoader(self.data, batch_size=128, shuffle=True, generator=torch.Generator().manual_seed(1))


class Rows(Dataset):
    """One dict per row; the default collate stacks them into a batch dict."""

    def __init__(self, x, u, targets):
        self.x, self.u, self.targets = x, u, targets

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"x": self.x[i], "u": self.u[i], "targets": self.targets[i]}


class TinyModel(nn.Module):
    """A user model: (x, t) → (delta (B, 2), sigma (B, 1)) as a plain tuple."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(2, 32), nn.Tanh(), nn.Linear(32, 2))

    def forward(self, x, t):
        out = self.net(x)
        return torch.cat([torch.zeros_like(out[:, :1]), out[:, :1]], 1), out[:, 1:]


def test_learner_trains_a_user_model_on_a_user_datamodule():
    torch.manual_seed(0)
    model = TinyModel()
    learner = ResidualLearner(model, lr=3e-2, orders=[1])
    dm = UserData()
    with training_context(1):
        trainer = L.Trainer(max_epochs=30, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                            enable_model_summary=False, accelerator="cpu", deterministic=True)
        trainer.fit(learner, datamodule=dm)
    x = torch.rand(512, 2) * 2 - 1
    with torch.no_grad():
        delta, sigma = model(x, torch.zeros(512))
    assert float((delta[:, 1] - torch.sin(x[:, 0])).abs().mean()) < 0.05
    assert float((sigma[:, 0] - (1 + x[:, 1] ** 2)).abs().mean()) < 0.05
    assert {"train_loss", "train_mse_h2"} <= set(trainer.callback_metrics)  # each order's loss is logged
    assert "train_mse_h1" not in trainer.callback_metrics  # order 1 not in the loss (orders=[1])


def test_replay_datamodule_from_tensors_splits_by_group_and_seed():
    n = 1000
    data = {"x": torch.randn(n, 3), "u": torch.randn(n, 1), "targets": torch.randn(n, 2)}
    groups = np.repeat(np.arange(10), 100)
    dm = ReplayDataModule(data, batch_size=64, val_fraction=0.2, seed=5, groups=groups)
    train, val = dm.split()
    assert len(np.intersect1d(groups[train], groups[val])) == 0 and len(np.unique(groups[val])) == 2
    again = ReplayDataModule(data, batch_size=64, val_fraction=0.2, seed=5, groups=groups)
    assert np.array_equal(again.split()[1], val)
    batches = [next(iter(m.train_dataloader()))["x"] for m in (dm, again)]
    assert torch.equal(*batches) and batches[0].shape == (64, 3)
    val_batch = next(iter(dm.val_dataloader()))
    assert set(val_batch) == {"x", "u", "targets"} and len(val_batch["x"]) == 200


def test_learner_with_replay_datamodule_and_validation():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(600, 1, generator=gen)
    u = torch.randn(600, 1, generator=gen)
    data = {"x": x, "u": u, "targets": (2 * x[:, 0] + 0.5 * u[:, 0])[:, None]}  # r = 1
    model = nn.Sequential(nn.Linear(1, 2))
    learner = ResidualLearner(lambda_model(model), lr=5e-2)
    with training_context(1):
        trainer = L.Trainer(max_epochs=40, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                            enable_model_summary=False, num_sanity_val_steps=0)
        trainer.fit(learner, datamodule=ReplayDataModule(data, batch_size=100, val_fraction=0.2, seed=0))
    assert float(trainer.callback_metrics["val_mse_h1"]) < 1e-3


def lambda_model(net: nn.Module) -> nn.Module:
    class M(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, x, t):
            out = self.net(x)
            return out[:, :1], out[:, 1:]

    return M()
