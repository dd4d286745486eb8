"""Small helpers shared across lpwm, with no lpwm imports: every module may use them.

- `sample_gauss`: a reparameterised draw from a diagonal Gaussian (or its mean);
- `wrap`: a command's help description wrapped for the terminal.
"""
from __future__ import annotations

import textwrap

import torch


def sample_gauss(mu: torch.Tensor, logvar: torch.Tensor, deterministic: bool) -> torch.Tensor:
    """mu + eps * exp(logvar / 2), eps ~ N(0, I) of mu's shape; mu itself when deterministic
    (the paper's reparameterisation, Appendix "Encoder"). Any shape; mu and logvar match."""
    return mu if deterministic else mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)


def wrap(text: str) -> str:
    """A help description wrapped to 88 columns (the raw formatter keeps the examples' layout)."""
    return textwrap.fill(text, 88)
