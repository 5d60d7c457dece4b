"""An elliptic obstacle: ``h = (p − center)ᵀ Q (p − center) − level``."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from hocbf import Barrier, ConfigError

from ._position import as_number, as_position, as_vector


class Ellipse(Barrier):
    """Stay outside an ellipse given by semi-``axes`` (and ``angle``, radians) or by the quadratic form
    ``matrix`` and ``level``; e.g. the paper's ``(x+1)² + 4(y+1)² − 1`` is ``center=(-1, -1), axes=(1, 0.5)``
    or ``center=(-1, -1), matrix=[[1, 0], [0, 4]], level=1``."""

    def __init__(self, center: Sequence[float] = (0.0, 0.0), axes: Sequence[float] | None = None,
                 angle: float = 0.0, matrix: Sequence[Sequence[float]] | None = None, level: float = 1.0,
                 position: Sequence[int] = (0, 1)) -> None:
        super().__init__()
        self.position = as_position("ellipse", position)
        d = len(self.position)
        self.center = as_vector("ellipse", "center", center, d)
        if (axes is None) == (matrix is None):
            raise ConfigError("ellipse needs exactly one of axes (semi-axes) or matrix (quadratic form)")
        if matrix is not None:
            Q = torch.as_tensor(matrix, dtype=torch.float64)
            if Q.shape != (d, d) or not torch.allclose(Q, Q.T) or bool((torch.linalg.eigvalsh(Q) <= 0).any()):
                raise ConfigError(f"ellipse matrix must be symmetric positive definite {d}x{d}, got {matrix!r}")
            level = as_number("ellipse", "level", level)
            if not level > 0:
                raise ConfigError(f"ellipse level must be > 0, got {level!r}")
            self.Q, self.level = Q, float(level)
        else:
            ax = as_vector("ellipse", "axes", axes, d)
            if bool((ax <= 0).any()):
                raise ConfigError(f"ellipse axes must be > 0, got {axes!r}")
            if d != 2 and angle:
                raise ConfigError("ellipse angle applies to 2-D positions only")
            angle = as_number("ellipse", "angle", angle)
            c, s = torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle))
            R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64) if d == 2 else torch.eye(d, dtype=torch.float64)
            self.Q, self.level = R @ torch.diag(ax**-2) @ R.T, 1.0

    def h(self, x: Tensor, t: Tensor) -> Tensor:
        d = x[:, self.position] - self.center.to(x)
        return torch.einsum("bi,ij,bj->b", d, self.Q.to(x), d) - self.level

    def __repr__(self) -> str:
        return f"Ellipse(center={self.center.tolist()}, Q={self.Q.tolist()}, level={self.level:g})"
