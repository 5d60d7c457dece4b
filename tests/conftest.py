"""Shared fixtures: float64 seeded states and the paper's unicycle set-up."""
from __future__ import annotations

import pytest
import torch

import hocbf

torch.set_num_threads(1)


@pytest.fixture
def rng() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


@pytest.fixture
def unicycle() -> hocbf.System:
    return hocbf.make_system("unicycle")


@pytest.fixture
def circle() -> hocbf.Barrier:
    return hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5)


def paper_starts(n: int, seed: int = 0, goal=(2.5, 2.5)) -> torch.Tensor:
    """Starts uniform in [-2.5, -1.5]² heading toward the goal plus N(0, 0.1²): ``(n, 3)``."""
    g = torch.Generator().manual_seed(seed)
    p = -2.5 + torch.rand(n, 2, generator=g, dtype=torch.float64)
    heading = torch.atan2(goal[1] - p[:, 1], goal[0] - p[:, 0]) + 0.1 * torch.randn(n, generator=g, dtype=torch.float64)
    return torch.cat([p, heading[:, None]], dim=1)


def interrupt_at_cell(monkeypatch, n: int = 2) -> tuple[list[str], object]:
    """Make the study runner raise KeyboardInterrupt as cell ``n`` starts; returns (cells started, the real
    ``run_cell``)."""
    from hocbf.study import runner

    real_run_cell, calls = runner.run_cell, []

    def stop_at(config, cell, progress=False):
        calls.append(cell.name)
        if len(calls) == n:
            raise KeyboardInterrupt
        return real_run_cell(config, cell, progress)

    monkeypatch.setattr(runner, "run_cell", stop_at)
    return calls, real_run_cell


def pytest_configure(config):
    config.addinivalue_line("markers", "engine_free: reads a study file only, so it runs on the mujoco-* studies "
                                       "where the mujoco extra is missing")


def pytest_collection_modifyitems(config, items):
    """Where the mujoco extra is missing, a test with a studies/mujoco-*.toml parameter is skipped, unless it is
    marked ``engine_free`` (it reads the file only: the schema, the loader)."""
    import importlib.util

    if importlib.util.find_spec("mujoco") is not None:
        return
    skip = pytest.mark.skip(reason='the study needs MuJoCo: pip install "hocbf[mujoco]"')
    for item in items:
        callspec = getattr(item, "callspec", None)
        if item.get_closest_marker("engine_free") is not None or callspec is None:
            continue
        if any("mujoco-" in str(getattr(v, "stem", "")) for v in callspec.params.values()):
            item.add_marker(skip)
