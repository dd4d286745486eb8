"""Small shared layers: RMSNorm and the reference's two-layer MLP heads."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class RMSNorm(nn.Module):
    """RMS normalisation with a learned gain `g` (reference parameter name).

    y = x / max(||x||_2, eps) * sqrt(d) * g, over the last axis.
    """

    def __init__(self, dim: int, eps: float = 1e-12):
        super().__init__()
        self.scale = dim ** 0.5
        self.eps = eps
        self.g = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(x, dim=-1, eps=self.eps) * self.scale * self.g


def mlp2(in_dim: int, hidden: int, out_dim: int, bias_out: bool = True) -> nn.Sequential:
    """Linear -> GELU -> Linear (indices 0 and 2 hold weights, as the reference's heads)."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim, bias=bias_out))


def norm_mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Linear -> RMSNorm -> GELU -> Linear (indices 0, 1, 3), the attribute-projection MLP."""
    return nn.Sequential(nn.Linear(in_dim, hidden), RMSNorm(hidden), nn.GELU(), nn.Linear(hidden, out_dim))
