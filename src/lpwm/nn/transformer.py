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
`forward` on the new window to rebuild it. Two things make that recomputation cheaper at the
same numerics: ``forward(..., last_only=True)`` computes, in the last block's temporal
sub-block and in the head, only the newest frame (the other frames' keys and values are still
computed: the newest frame attends to them), and a `ModulationCache` keeps the AdaLN
modulations c_proj(c) of every block when the condition does not depend on the frames'
content (the context module without actions: token and frame embeddings only), so a window
of the same length and start reuses them.

The condition c may be smaller than x along the batch axis (broadcast, e.g. [1, T, N, D] when
it is the same for every sequence): the modulations are computed on c's own size and
broadcast, never on a copy expanded to x's.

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

    x: [P, Q, L, D] or [S, L, D] (P*Q or S independent sequences of length L). Dropout on the
    attention weights and on the output is applied only in training.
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
        """[P, Q, L, D] -> [P*Q, H, L, hd]."""
        p, q, n, d = t.shape
        return t.reshape(p * q, n, self.heads, d // self.heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, causal: bool = False,
                past: Optional[tuple[torch.Tensor, torch.Tensor]] = None,
                key_mask: Optional[torch.Tensor] = None, last_only: bool = False,
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (out [P, Q, L, D], k, v) with k, v [P*Q, H, L, hd] of x alone (out [S, L, D]
        and k, v [S, H, L, hd] for x [S, L, D]).

        past: keys/values [P*Q, H, L_past, hd] of earlier positions that every query may
        attend to (the cached history of a causal sequence); `causal` masks within x only, so
        it must be False when x is a single new position.
        key_mask: bool [P, Q, L] (or broadcastable to it), True where a key may be attended to
        (no past, not causal).
        last_only: only the last position queries (out [P, Q, 1, D]); with `causal` it sees
        every position, so the mask is not needed.
        """
        if x.dim() == 3:
            out, k, v = self(x[None], causal, past,
                             None if key_mask is None else key_mask[None], last_only)
            return out[0], k, v
        p, qn = x.shape[:2]
        xq = x[:, :, -1:] if last_only else x
        q, k, v = self._split(self.query(xq)), self._split(self.key(x)), self._split(self.value(x))
        k_all, v_all = k, v
        if past is not None:
            k_all, v_all = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)
        mask = None
        if key_mask is not None:  # [P, Q, L] -> [P*Q, 1, 1, L]
            mask = key_mask.expand(p, qn, key_mask.shape[-1]).reshape(p * qn, 1, 1, -1)
        y = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=mask,
                                           is_causal=causal and not last_only,
                                           dropout_p=self.dropout if self.training else 0.0)
        _, _, n, hd = y.shape
        y = y.transpose(1, 2).reshape(p, qn, n, self.heads * hd)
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

    x: [P, Q, L, D] (attention along L); the modulation c_proj(c) [.., 6D] broadcastable to
    [P, Q, L, 6D]. ``causal`` makes the attention causal along L (the temporal block).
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

    def forward(self, x: torch.Tensor, mod: torch.Tensor,
                past: Optional[tuple[torch.Tensor, torch.Tensor]] = None,
                key_mask: Optional[torch.Tensor] = None, last_only: bool = False,
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (x_out, k, v); k, v are this block's attention keys/values of x.

        mod: this block's modulation ``c_proj(c)``. key_mask: bool, True = may be attended to
        (see `Attention`). last_only: x_out holds only the last position [P, Q, 1, D] (the keys
        and values still cover every position)."""
        scale_a, scale_b, shift_a, shift_b, gate_a, gate_b = mod.chunk(6, dim=-1)
        h, k, v = self.attn((1 + scale_a) * self.ln1(x) + shift_a,
                            causal=self.causal and past is None, past=past, key_mask=key_mask,
                            last_only=last_only)
        if last_only:
            x = x[:, :, -1:]
            scale_b, shift_b, gate_a, gate_b = (t[:, :, -1:] for t in (scale_b, shift_b, gate_a, gate_b))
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

    def forward(self, x: torch.Tensor, mod: torch.Tensor) -> torch.Tensor:
        """x [..., D], mod = c_proj(c) broadcastable to [..., 2D] -> [..., out_dim]."""
        scale, shift = mod.chunk(2, dim=-1)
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


@dataclass
class Modulations:
    """The AdaLN modulations c_proj(c) of one window: ``blocks[i]`` = (spatial [Bc, T, N, 6D],
    temporal [Bc, T, N, 6D]) of block i, ``head`` [Bc, T, N, 2D] (each may be 1 along any axis
    where the condition is, and broadcasts there)."""

    blocks: list[tuple[torch.Tensor, torch.Tensor]]
    head: torch.Tensor

    def _map(self, fn, *others: Modulations) -> Modulations:
        blocks = [tuple(fn(*ts) for ts in zip(pair, *(o.blocks[i] for o in others), strict=True))
                  for i, pair in enumerate(self.blocks)]
        return Modulations(blocks, fn(self.head, *(o.head for o in others)))  # type: ignore[arg-type]

    def __add__(self, other: Modulations) -> Modulations:
        return self._map(torch.add, other)

    @staticmethod
    def cat(parts: list[Modulations]) -> Modulations:
        """Concatenate along the frame axis (dim 1)."""
        return parts[0]._map(lambda *ts: torch.cat(ts, 1), *parts[1:])


@dataclass
class ModulationCache:
    """`Modulations` by (first frame, frames, shape of c) for a sequence of calls whose
    condition c is the same every time and does not depend on the frames' content (the context
    module without actions during one rollout). A window with the same start and length
    reuses them."""

    entries: dict[tuple, Modulations] = field(default_factory=dict)


class SpatioTemporalBlock(nn.Module):
    """Spatial attention within each frame, then (causal) temporal attention per token."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, causal: bool = True):
        super().__init__()
        self.spatio_block = AdaLNBlock(dim, heads, dropout, causal=False)
        self.temp_block = AdaLNBlock(dim, heads, dropout, causal=causal)

    def modulations(self, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """cond [Bc, T, N, D] (broadcastable) -> (spatial, temporal) modulations [.., 6D]."""
        return self.spatio_block.c_proj(cond), self.temp_block.c_proj(cond)

    def forward(self, x: torch.Tensor, mods: tuple[torch.Tensor, torch.Tensor],
                past: Optional[tuple[torch.Tensor, torch.Tensor]] = None,
                key_mask: Optional[torch.Tensor] = None, last_only: bool = False,
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x: [B, T, N, D]; mods: `modulations` of the condition, broadcastable to
        [B, T, N, 6D]; past: temporal keys/values [B*N, H, t, hd] of earlier frames;
        key_mask: bool [B, N], True = a real token (spatial attention only, module docstring);
        last_only: the output holds only the last frame ([B, 1, N, D]).

        Returns (x_out [B, T, N, D], k, v) with k, v the temporal keys/values of these T frames.
        """
        mod_s, mod_t = mods
        km = None if key_mask is None else key_mask[:, None]  # [B, 1, N]
        x = self.spatio_block(x.contiguous(), mod_s, key_mask=km)[0]
        xt = x.transpose(1, 2).contiguous()  # [B, N, T, D]: attention along the frames
        xt, k, v = self.temp_block(xt, mod_t.transpose(1, 2), past=past, last_only=last_only)
        return xt.transpose(1, 2), k, v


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

    def _condition(self, t: int, c: Optional[torch.Tensor], start: int) -> torch.Tensor:
        """c + the temporal embedding of frames start..start+t-1: [Bc, t, N or 1, D] (not
        expanded to the tokens' batch)."""
        if start + t > self.block_size:
            raise ValueError(f"frames {start}..{start + t - 1} exceed block_size={self.block_size}")
        pos_t = self.pos_embed_t_embedding[0, 0, start:start + t][None, :, None, :]  # [1, T, 1, D]
        return pos_t if c is None else c + pos_t

    def modulations(self, c: Optional[torch.Tensor], start: int, t: int,
                    cache: Optional[ModulationCache] = None) -> Modulations:
        """The AdaLN modulations of every block and of the head for frames start..start+t-1
        under condition c (see `forward`), from `cache` when it holds them (and stored there)."""
        key = (start, t, None if c is None else tuple(c.shape))
        if cache is not None and key in cache.entries:
            return cache.entries[key]
        cond = self._condition(t, c, start)
        mods = Modulations([blk.modulations(cond) for blk in self.blocks], self.head.c_proj(cond))
        if cache is not None:
            cache.entries[key] = mods
        return mods

    def frame_modulations(self, c: torch.Tensor) -> Modulations:
        """The modulations of a condition c [B, T, N, D] *without* the temporal embedding
        (c_proj(c), biases included). c_proj is linear, so adding `position_modulations`
        gives `modulations(c, start, t)` up to float rounding: a rollout computes a frame's
        part once and reuses it at every position a sliding window gives the frame."""
        return Modulations([blk.modulations(c) for blk in self.blocks], self.head.c_proj(c))

    def position_modulations(self, start: int, t: int) -> Modulations:
        """The temporal embedding's part of the modulations of frames start..start+t-1:
        c_proj's weights (no bias) applied to it, [1, t, 1, 6D] per block ([1, t, 1, 2D] head)."""
        pos_t = self._condition(t, None, start)

        def lin(layer: nn.Linear) -> torch.Tensor:
            return F.linear(pos_t, layer.weight)
        return Modulations([(lin(b.spatio_block.c_proj), lin(b.temp_block.c_proj))
                            for b in self.blocks], lin(self.head.c_proj))

    def run(self, x: torch.Tensor, mods: Modulations, cache: Optional[KVCache] = None,
            key_mask: Optional[torch.Tensor] = None, last_only: bool = False) -> torch.Tensor:
        """`forward` (an empty or no cache) or `step` (a filled cache, one frame) with the
        modulations given: x [B, T, N, D], mods of frames cache.length.. (`modulations`, or
        `frame_modulations` + `position_modulations`). Returns [B, T or 1, N, out_dim]."""
        if cache is not None and cache.length and x.shape[1] != 1:
            raise ValueError("run() extends a filled cache by one frame only")
        return self._run(x, mods, cache, key_mask, last_only)

    def _run(self, x: torch.Tensor, mods: Modulations, cache: Optional[KVCache],
             key_mask: Optional[torch.Tensor], last_only: bool) -> torch.Tensor:
        start = cache.length if cache is not None else 0
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            past = (cache.keys[i], cache.values[i]) if start else None
            x, k, v = block(x, mods.blocks[i], past=past, key_mask=key_mask,
                            last_only=last_only and i == last)
            if cache is None:
                continue
            if start:
                cache.keys[i] = torch.cat([cache.keys[i], k], dim=2)
                cache.values[i] = torch.cat([cache.values[i], v], dim=2)
            else:
                cache.keys.append(k)
                cache.values.append(v)
        return self.head(x, mods.head[:, -1:] if last_only else mods.head)

    def forward(self, x: torch.Tensor, c: Optional[torch.Tensor] = None,
                cache: Optional[KVCache] = None,
                key_mask: Optional[torch.Tensor] = None, last_only: bool = False,
                mod_cache: Optional[ModulationCache] = None) -> torch.Tensor:
        """x: [B, T, N, D]; c: None or broadcastable to [B, T, N, D] (without the temporal
        embedding, which is added here). Returns [B, T, N, out_dim].

        cache: an empty `KVCache` to fill with the temporal keys/values of these T frames, so
        that `step` can continue the sequence. key_mask: bool [B, N], True = a real token
        (padded tokens are left out of the spatial attention's keys; module docstring).
        last_only: return only the last frame's outputs [B, 1, N, out_dim] (the last block's
        temporal sub-block and the head compute only that frame). mod_cache: reuse the
        modulations across calls with the same condition (`ModulationCache`).
        """
        if cache is not None and cache.length:
            raise ValueError("forward() fills an empty cache; use step() to extend one")
        return self._run(x, self.modulations(c, 0, x.shape[1], mod_cache), cache, key_mask,
                         last_only)

    def step(self, x_new: torch.Tensor, c_new: Optional[torch.Tensor],
             cache: KVCache, key_mask: Optional[torch.Tensor] = None,
             mod_cache: Optional[ModulationCache] = None) -> torch.Tensor:
        """Run one new frame after the frames in `cache` and append its keys/values.

        x_new: [B, 1, N, D]; c_new: None or broadcastable to it (frame index = cache.length);
        key_mask and mod_cache as in `forward`.
        Returns [B, 1, N, out_dim], equal to the last frame of `forward` over all frames.
        An empty cache starts a new sequence.
        """
        if not self.causal:
            raise ValueError("step() needs causal temporal attention")
        if x_new.shape[1] != 1:
            raise ValueError(f"step() takes one frame, got x_new of shape {tuple(x_new.shape)}")
        return self._run(x_new, self.modulations(c_new, cache.length, 1, mod_cache), cache,
                         key_mask, False)
