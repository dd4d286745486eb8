"""Causal spatio-temporal AdaLN-Zero transformer of the context and dynamics modules
(paper Sec. 4 and Appendix "Dynamics"; docs/reference.md §3.1, `ParticleSpatioTemporalTransformer`).

Layout: tokens x [B, T, N, D] (T frames, N tokens per frame) and a per-token condition
c [B, T, N, D]. Each `SpatioTemporalBlock` runs

1. a spatial block: self-attention over the N tokens of each frame ([B*T, N, D]), then
2. a temporal block: causal self-attention over each token's history ([B*N, T, D]).

Each sub-block is pre-norm (RMSNorm) with AdaLN-Zero modulation from c:

    scale_a, scale_b, shift_a, shift_b, gate_a, gate_b = c_proj(c).chunk(6)
    x = x + gate_a * Attn((1 + scale_a) * RMSNorm(x) + shift_a)
    x = x + gate_b * MLP((1 + scale_b) * RMSNorm(x) + shift_b)

c_proj is zero-initialised, so every block starts as the identity. A learned temporal
embedding [1, 1, block_size, D] is added to c (never to x), so the frame index enters only
through AdaLN. The final layer is Linear(D, out)((1 + scale) * RMSNorm(x) + shift) with
scale, shift = c_proj(c).chunk(2).

Rollouts: `forward(x, c, cache=KVCache())` also fills the cache with the temporal keys/values
of every layer; `step(x_new, c_new, cache)` then runs one new frame against it (and appends it),
which equals the full causal pass over the longer sequence. The temporal embedding is absolute,
so a cache is only valid while the window keeps its start: once a sliding window shifts, run
`forward` on the new window to rebuild it.

Padding: `key_mask` [B, N] (True = a real token) removes padded tokens (the language tokens past
an instruction's end) from the keys of the spatial attention. That is the only place where tokens
mix (the temporal attention runs per token, AdaLN and the MLPs per token), so a padded token can
then never influence a real one; its own output is meaningless and must be discarded.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from lpwm.nn.layers import RMSNorm


class Attention(nn.Module):
    """Multi-head self-attention without biases (reference `ParticleSelfAttention`).

    x: [S, L, D] (S independent sequences of length L). Dropout on the attention weights and on
    the output is applied only in training.
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim={dim} must be divisible by heads={heads}")
        self.heads = heads
        self.dropout = dropout
        self.key = nn.Linear(dim, dim, bias=False)
        self.query = nn.Linear(dim, dim, bias=False)
        self.value = nn.Linear(dim, dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)
        self.resid_drop = nn.Dropout(dropout)

    def _split(self, t: torch.Tensor) -> torch.Tensor:
        s, n, d = t.shape
        return t.view(s, n, self.heads, d // self.heads).transpose(1, 2)  # [S, H, L, hd]

    def forward(self, x: torch.Tensor, causal: bool = False,
                past: Optional[tuple[torch.Tensor, torch.Tensor]] = None,
                key_mask: Optional[torch.Tensor] = None,
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (out [S, L, D], k, v) with k, v [S, H, L, hd] of x alone.

        past: keys/values [S, H, L_past, hd] of earlier positions that every query may attend
        to (the cached history of a causal sequence); `causal` masks within x only, so it
        must be False when x is a single new position.
        key_mask: bool [S, L], True where a key may be attended to (no past, not causal).
        """
        q, k, v = self._split(self.query(x)), self._split(self.key(x)), self._split(self.value(x))
        k_all, v_all = k, v
        if past is not None:
            k_all, v_all = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)
        mask = None if key_mask is None else key_mask[:, None, None, :]  # [S, 1, 1, L]
        y = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=mask, is_causal=causal,
                                           dropout_p=self.dropout if self.training else 0.0)
        s, _, n, hd = y.shape
        y = y.transpose(1, 2).reshape(s, n, self.heads * hd)
        return self.resid_drop(self.proj(y)), k, v


class Mlp(nn.Module):
    """Linear(D, 4D) -> GELU -> Linear(4D, D) -> dropout (reference `MLP`)."""

    def __init__(self, dim: int, dropout: float = 0.0, mult: int = 4):
        super().__init__()
        self.fc_1 = nn.Linear(dim, mult * dim)
        self.act = nn.GELU()
        self.proj = nn.Linear(mult * dim, dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.proj(self.act(self.fc_1(x))))


class AdaLNBlock(nn.Module):
    """Pre-norm attention + MLP block with AdaLN-Zero conditioning (module docstring).

    x, c: [S, L, D]. ``causal`` makes the attention causal along L (the temporal block).
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, causal: bool = False):
        super().__init__()
        self.causal = causal
        self.ln1 = RMSNorm(dim)
        self.ln2 = RMSNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.mlp = Mlp(dim, dropout)
        self.c_proj = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.c_proj.weight)
        nn.init.zeros_(self.c_proj.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor,
                past: Optional[tuple[torch.Tensor, torch.Tensor]] = None,
                key_mask: Optional[torch.Tensor] = None,
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (x_out, k, v); k, v are this block's attention keys/values of x.
        key_mask: bool [S, L] (True = may be attended to), see `Attention`."""
        scale_a, scale_b, shift_a, shift_b, gate_a, gate_b = self.c_proj(c).chunk(6, dim=-1)
        h, k, v = self.attn((1 + scale_a) * self.ln1(x) + shift_a,
                            causal=self.causal and past is None, past=past, key_mask=key_mask)
        x = x + gate_a * h
        x = x + gate_b * self.mlp((1 + scale_b) * self.ln2(x) + shift_b)
        return x, k, v


class FinalAdaLN(nn.Module):
    """Final layer: Linear(D, out)((1 + scale) * RMSNorm(x) + shift), (scale, shift) from c."""

    def __init__(self, dim: int, out_dim: int):
        super().__init__()
        self.norm = RMSNorm(dim)
        self.head = nn.Linear(dim, out_dim)
        self.c_proj = nn.Linear(dim, 2 * dim)
        nn.init.zeros_(self.c_proj.weight)
        nn.init.zeros_(self.c_proj.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        scale, shift = self.c_proj(c).chunk(2, dim=-1)
        return self.head((1 + scale) * self.norm(x) + shift)


@dataclass
class KVCache:
    """Temporal keys/values of every layer for the frames seen so far.

    keys[l], values[l]: [B*N, H, t, hd], with t = `length` frames (frame index 0..t-1 of the
    current window, which fixes the temporal embedding of the next frame).
    """

    keys: list[torch.Tensor] = field(default_factory=list)
    values: list[torch.Tensor] = field(default_factory=list)

    @property
    def length(self) -> int:
        return 0 if not self.keys else self.keys[0].shape[2]


class SpatioTemporalBlock(nn.Module):
    """Spatial attention within each frame, then (causal) temporal attention per token."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, causal: bool = True):
        super().__init__()
        self.spatio_block = AdaLNBlock(dim, heads, dropout, causal=False)
        self.temp_block = AdaLNBlock(dim, heads, dropout, causal=causal)

    def forward(self, x: torch.Tensor, c: torch.Tensor,
                past: Optional[tuple[torch.Tensor, torch.Tensor]] = None,
                key_mask: Optional[torch.Tensor] = None,
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x, c: [B, T, N, D]; past: temporal keys/values [B*N, H, t, hd] of earlier frames;
        key_mask: bool [B, N], True = a real token (spatial attention only, module docstring).

        Returns (x_out [B, T, N, D], k, v) with k, v the temporal keys/values of these T frames.
        """
        b, t, n, d = x.shape
        if key_mask is not None:
            key_mask = key_mask[:, None].expand(b, t, n).reshape(b * t, n)
        x = self.spatio_block(x.reshape(b * t, n, d), c.reshape(b * t, n, d),
                              key_mask=key_mask)[0].view(b, t, n, d)
        xt = x.transpose(1, 2).reshape(b * n, t, d)
        ct = c.transpose(1, 2).reshape(b * n, t, d)
        xt, k, v = self.temp_block(xt, ct, past=past)
        return xt.view(b, n, t, d).transpose(1, 2), k, v


class SpatioTemporalTransformer(nn.Module):
    """Stack of `SpatioTemporalBlock`s with a learned temporal AdaLN embedding and an AdaLN head.

    Args:
        dim: token width D; heads: attention heads; layers: number of blocks;
        block_size: the most frames a sequence may have (size of the temporal embedding);
        out_dim: width of the head's output; dropout: attention and residual dropout
        (training only); causal: causal temporal attention.

    Parameter names follow the reference: ``pos_embed_t_embedding`` [1, 1, block_size, D],
    ``blocks.<i>.spatio_block.*``, ``blocks.<i>.temp_block.*``, ``head.*``.
    """

    def __init__(self, dim: int, heads: int, layers: int, block_size: int, out_dim: int,
                 dropout: float = 0.0, causal: bool = True, init_std: float = 0.02):
        super().__init__()
        self.block_size = block_size
        self.causal = causal
        self.pos_embed_t_embedding = nn.Parameter(init_std * torch.randn(1, 1, block_size, dim))
        self.blocks = nn.ModuleList(
            SpatioTemporalBlock(dim, heads, dropout, causal) for _ in range(layers))
        self.head = FinalAdaLN(dim, out_dim)

    def _condition(self, x: torch.Tensor, c: Optional[torch.Tensor], start: int) -> torch.Tensor:
        """c + the temporal embedding of frames start..start+T-1, expanded to x's shape."""
        t = x.shape[1]
        if start + t > self.block_size:
            raise ValueError(f"frames {start}..{start + t - 1} exceed block_size={self.block_size}")
        pos_t = self.pos_embed_t_embedding[0, 0, start:start + t][None, :, None, :]  # [1, T, 1, D]
        cond = pos_t if c is None else c + pos_t
        return cond.expand_as(x)

    def forward(self, x: torch.Tensor, c: Optional[torch.Tensor] = None,
                cache: Optional[KVCache] = None,
                key_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """x: [B, T, N, D]; c: None or broadcastable to [B, T, N, D] (without the temporal
        embedding, which is added here). Returns [B, T, N, out_dim].

        cache: an empty `KVCache` to fill with the temporal keys/values of these T frames, so
        that `step` can continue the sequence. key_mask: bool [B, N], True = a real token
        (padded tokens are left out of the spatial attention's keys; module docstring).
        """
        if cache is not None and cache.length:
            raise ValueError("forward() fills an empty cache; use step() to extend one")
        cond = self._condition(x, c, 0)
        for block in self.blocks:
            x, k, v = block(x, cond, key_mask=key_mask)
            if cache is not None:
                cache.keys.append(k)
                cache.values.append(v)
        return self.head(x, cond)

    def step(self, x_new: torch.Tensor, c_new: Optional[torch.Tensor],
             cache: KVCache, key_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Run one new frame after the frames in `cache` and append its keys/values.

        x_new: [B, 1, N, D]; c_new: None or broadcastable to it (frame index = cache.length);
        key_mask as in `forward`.
        Returns [B, 1, N, out_dim], equal to the last frame of `forward` over all frames.
        An empty cache starts a new sequence.
        """
        if not self.causal:
            raise ValueError("step() needs causal temporal attention")
        if x_new.shape[1] != 1:
            raise ValueError(f"step() takes one frame, got x_new of shape {tuple(x_new.shape)}")
        start = cache.length
        cond = self._condition(x_new, c_new, start)
        x = x_new
        for i, block in enumerate(self.blocks):
            past = (cache.keys[i], cache.values[i]) if start else None
            x, k, v = block(x, cond, past=past, key_mask=key_mask)
            if start:
                cache.keys[i] = torch.cat([cache.keys[i], k], dim=2)
                cache.values[i] = torch.cat([cache.values[i], v], dim=2)
            else:
                cache.keys.append(k)
                cache.values.append(v)
        return self.head(x, cond)
