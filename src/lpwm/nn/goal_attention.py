"""A goal path for the latent policy's head (not in the paper or the reference; the switch
`WorldConfig.policy_goal_layers`, default 0 = off).

In the reference the goal image reaches the context module only as an AdaLN condition: goal
token m, projected, is added to the condition of particle token m (`lpwm.context`). The goal's
cube therefore modulates whichever token sits at the goal's patch, not the token where the cube
is now, and only the backbone's attention can carry it across. On the pusher the latent policy
of such a model hardly uses its goal: with another episode's goal image its decoded actions
move by 0.27 against GCBC's 0.64 (docs/policy-measured.md).

`GoalAttentionStack` (`policy_goal_layers` blocks of `GoalAttention`) refines the backbone
token h_t of every particle before the prior head reads it. It first adds a linear embedding of
the particle's own state at t (position and transparency, `particle_state`; the backbone's
tokens carry it poorly: a throwaway regression from h_t and the goal tokens to the action
reached a validation L1 of 0.905 after 500 steps, 0.780 with the state added). Each block:
each token attends to all of the goal's projected tokens (cross-attention), then to the other
tokens of its frame (self-attention), then passes an MLP; three pre-norm residual branches.
Their output projections start at zero, so that a trained world model given the module
(`lpwm policy ground --goal-attention N`) starts from exactly its own latent policy.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn


class GoalAttention(nn.Module):
    """h [B, F, n, D] (backbone tokens, one set per frame) and goal tokens g [B, 1, n_g, D] (or
    None: the cross-attention is skipped) -> refined tokens [B, F, n, D]. D % heads == 0."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"GoalAttention: heads={heads} must divide dim={dim}")
        self.heads = heads
        self.norm_q, self.norm_goal = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.q, self.kv, self.cross_out = nn.Linear(dim, dim), nn.Linear(dim, 2 * dim), nn.Linear(dim, dim)
        self.norm_self = nn.LayerNorm(dim)
        self.qkv, self.self_out = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        for out in (self.cross_out, self.self_out, self.mlp[-1]):
            nn.init.zeros_(out.weight)
            nn.init.zeros_(out.bias)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """[N, L, D] -> [N, heads, L, D/heads]."""
        n, l, d = x.shape
        return x.view(n, l, self.heads, d // self.heads).transpose(1, 2)

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        y = F.scaled_dot_product_attention(self._heads(q), self._heads(k), self._heads(v))
        return y.transpose(1, 2).flatten(2)

    def forward(self, h: torch.Tensor, goal: Optional[torch.Tensor] = None) -> torch.Tensor:
        b, f, n, d = h.shape
        x = h.reshape(b * f, n, d)
        if goal is not None:
            if goal.shape[0] != b or goal.shape[-1] != d:
                raise ValueError(f"GoalAttention: goal tokens {list(goal.shape)} do not fit "
                                 f"tokens {list(h.shape)} (expected [{b}, 1, n_g, {d}])")
            g = goal.reshape(b, 1, -1, d).expand(b, f, -1, d).reshape(b * f, -1, d)
            k, v = self.kv(self.norm_goal(g)).chunk(2, dim=-1)
            x = x + self.cross_out(self._attend(self.q(self.norm_q(x)), k, v))
        q, k, v = self.qkv(self.norm_self(x)).chunk(3, dim=-1)
        x = x + self.self_out(self._attend(q, k, v))
        x = x + self.mlp(self.norm_mlp(x))
        return x.view(b, f, n, d)


def particle_state(pos: torch.Tensor, transp: torch.Tensor) -> torch.Tensor:
    """Per-token particle state: pos [B, F, M, 2] and transp [B, F, M, 1] -> [B, F, M+1, 3] =
    (position, transparency) per particle and zeros for the background token (last, as in the
    context module's tokens and latent actions). Read by the goal-attention head and by a
    state-aware mapping network (`MappingConfig.state_dim=3`), where it says where the particle
    is whose latent action says that it switches on or moves."""
    x = torch.cat([pos, transp], -1)
    return torch.cat([x, x.new_zeros(*x.shape[:-2], 1, x.shape[-1])], -2)


STATE_DIM = 3  # values per token of `particle_state`


class GoalAttentionStack(nn.Module):
    """`layers` `GoalAttention` blocks in sequence, after adding Linear(state) to the tokens:
    h [B, F, n, D], goal [B, 1, n_g, D] or None, state [B, F, n, 3] (`particle_state`) or None
    -> [B, F, n, D] (the identity at initialisation: the state embedding starts at zero)."""

    def __init__(self, dim: int, heads: int, layers: int):
        super().__init__()
        if layers < 1:
            raise ValueError(f"GoalAttentionStack: layers={layers} must be >= 1")
        self.state_in = nn.Linear(STATE_DIM, dim)
        nn.init.zeros_(self.state_in.weight)
        nn.init.zeros_(self.state_in.bias)
        self.blocks = nn.ModuleList(GoalAttention(dim, heads) for _ in range(layers))

    def forward(self, h: torch.Tensor, goal: Optional[torch.Tensor] = None,
                state: Optional[torch.Tensor] = None) -> torch.Tensor:
        if state is not None:
            h = h + self.state_in(state)
        for block in self.blocks:
            h = block(h, goal)
        return h
