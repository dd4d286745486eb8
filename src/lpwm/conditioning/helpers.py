"""Conditioning inputs for training and rollouts (paper Appendix "Context" conditioning
paragraphs; docs/conditioning.md).

A dataset that carries a conditioning delivers it in `lpwm.types.Batch`: ``actions``
[B, F, A], ``text_embed``/``text_mask`` or ``instruction`` strings, ``goal`` [B, V, H, W, 3].
The model folds views into the batch (b*V + v). These helpers turn a batch, or what a user
gives (new actions, a new instruction, a new goal image), into the model's inputs:

    roll = conditioned_rollout(model, batch, cond=2, horizon=10)             # the data's own
    roll = conditioned_rollout(model, batch, 2, 10, actions=new_actions)    # [B, F, A] or [F, A]
    roll = conditioned_rollout(model, batch, 2, 10, instruction="push the red cube up")
    roll = conditioned_rollout(model, batch, 2, 10, goal=goal_image)        # uint8 [V, H, W, 3]

``clip`` may also be a float tensor [B*V, F, 3, H, W] in [0, 1] (views folded), with every
conditioning given explicitly.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np
import torch

from lpwm.conditioning.text import TextEncoder, text_encoder_for
from lpwm.config import WorldConfig
from lpwm.nn.tokens import TextTokens
from lpwm.types import Batch


@dataclass
class ConditionInputs:
    """Model inputs with views folded into the batch: clip [B*V, F, 3, H, W] in [0, 1],
    actions [B*V, F, A], lang `TextTokens` ([B, K, E] + mask), goal [B*V, 3, H, W]."""

    clip: torch.Tensor
    actions: Optional[torch.Tensor] = None
    lang: Optional[TextTokens] = None
    goal: Optional[torch.Tensor] = None


def _as_tensor(x, device=None) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t.to(device) if device is not None else t


def text_tokens(world: WorldConfig, texts: Sequence[str] | str | None = None,
                embed: Optional[torch.Tensor] = None, mask: Optional[torch.Tensor] = None,
                encoder: Optional[TextEncoder] = None, device=None) -> TextTokens:
    """Language tokens for a model: precomputed ``embed`` [B, K, E] (+ ``mask`` [B, K]) when
    given, else the instructions ``texts`` through the model's text encoder (``encoder``
    overrides `text_encoder_for(world)`). The width is checked against ``language_dim``."""
    if embed is None:
        if texts is None:
            raise ValueError(f"model.world.language_dim={world.language_dim}: give instructions "
                             "or precomputed text embeddings")
        enc = encoder if encoder is not None else text_encoder_for(world)
        if enc is None:
            raise ValueError("model.world.text_encoder='precomputed': the data must carry "
                             "text_embed; to embed instructions on the fly choose 'minilm' or "
                             "'t5' (or pass an encoder)")
        tok = enc.encode(texts, device=device)
    else:
        tok = TextTokens(_as_tensor(embed, device).float(),
                         None if mask is None else _as_tensor(mask, device).bool())
    if tok.embed.shape[-1] != world.language_dim:
        raise ValueError(f"text embeddings are {tok.embed.shape[-1]}-d but the model expects "
                         f"model.world.language_dim={world.language_dim}")
    return tok


def fill_text(batch: Batch, world: WorldConfig, encoder: Optional[TextEncoder] = None) -> Batch:
    """The batch with ``text_embed``/``text_mask`` set (tensors): kept when the data carries
    them, else computed from ``batch.instruction``. Unchanged without language conditioning."""
    if world.language_dim <= 0:
        return batch
    if isinstance(batch.text_embed, TextTokens):
        tok = batch.text_embed
    elif batch.text_embed is not None:
        tok = text_tokens(world, embed=batch.text_embed, mask=batch.text_mask)
    elif batch.instruction is not None:
        tok = text_tokens(world, batch.instruction, encoder=encoder, device=batch.frames.device)
    else:
        raise ValueError(f"the model is language-conditioned (model.world.language_dim="
                         f"{world.language_dim}) but the batch carries neither text_embed nor "
                         "instruction")
    return replace(batch, text_embed=tok.embed, text_mask=tok.mask)


def fold_actions(actions, n_views: int, batch_size: Optional[int] = None, action_dim: int = 0,
                 device=None) -> torch.Tensor:
    """Actions [B, F, A] (or [F, A], the same for every clip) -> float [B*V, F, A]."""
    a = _as_tensor(actions, device).float()
    if a.dim() == 2:
        a = a[None].expand(batch_size or 1, -1, -1)
    if a.dim() != 3:
        raise ValueError(f"actions must be [B, F, A] or [F, A], got shape {tuple(a.shape)}")
    if action_dim and a.shape[-1] != action_dim:
        raise ValueError(f"actions have {a.shape[-1]} dimensions, the model expects "
                         f"model.world.action_dim={action_dim}")
    if batch_size is not None and a.shape[0] != batch_size:
        raise ValueError(f"actions are for {a.shape[0]} clips, the clip batch has {batch_size}")
    return a.repeat_interleave(n_views, 0) if n_views > 1 else a


def fold_goal(goal, n_views: int, batch_size: int, device=None) -> torch.Tensor:
    """A goal image -> float [B*V, 3, H, W] in [0, 1].

    uint8 images are channel-last as stored ([H, W, 3], [V, H, W, 3] or [B, V, H, W, 3]; with one
    view [B, H, W, 3] too); float images are channel-first in [0, 1] with the same leading axes.
    A goal without a batch axis is used for every clip.
    """
    g = _as_tensor(goal, device)
    if g.dtype == torch.uint8:
        g = g.movedim(-1, -3).float() / 255.0
    else:
        g = g.float()
    if g.dim() == 3:
        g = g[None, None]
    elif g.dim() == 4:
        g = g[None] if n_views > 1 else g[:, None]
    if g.dim() != 5 or g.shape[1] != n_views or g.shape[2] != 3:
        raise ValueError(f"goal: expected {n_views} view(s) of 3-channel images, got shape "
                         f"{tuple(_as_tensor(goal).shape)}")
    if g.shape[0] not in (1, batch_size):
        raise ValueError(f"goal is for {g.shape[0]} clips, the clip batch has {batch_size}")
    return g.expand(batch_size, -1, -1, -1, -1).flatten(0, 1)


def condition_inputs(model, clip, actions=None, instruction=None, text_embed=None,
                     text_mask=None, goal=None, encoder: Optional[TextEncoder] = None
                     ) -> ConditionInputs:
    """Inputs for `model.rollout` from a `Batch` (its own conditioning) or a float clip
    [B*V, F, 3, H, W], with any of actions / instruction (or text_embed + text_mask) / goal
    given by the user replacing the data's. Every conditioning the model was built with must
    be available; giving one it was built without is an error."""
    cfg = model.cfg
    w, v = cfg.world, cfg.particles.n_views
    built = {"actions": (w.action_dim > 0, "model.world.action_dim"),
             "language": (w.language_dim > 0, "model.world.language_dim"),
             "goal": (w.goal_condition, "model.world.goal_condition")}
    user = {"actions": actions is not None,
            "language": instruction is not None or text_embed is not None,
            "goal": goal is not None}
    for k, (on, option) in built.items():
        if user[k] and not on:
            raise ValueError(f"the model was built without {k} conditioning ({option}); it cannot "
                             f"use the {k} given")
    if isinstance(clip, Batch):
        batch = clip
        x = batch.images().transpose(1, 2).flatten(0, 1)
        actions = batch.actions if actions is None else actions
        if instruction is None and text_embed is None:
            text_embed, text_mask, instruction = batch.text_embed, batch.text_mask, batch.instruction
        goal = batch.goal if goal is None else goal
    else:
        x = clip
    device = x.device
    b = x.shape[0] // v
    given = {"actions": actions is not None,
             "language": instruction is not None or text_embed is not None,
             "goal": goal is not None}
    for k, (on, option) in built.items():
        if on and not given[k]:
            raise ValueError(f"the model is conditioned on {k} ({option}) and none was given or "
                             f"carried by the data: pass {k}")
    out = ConditionInputs(x)
    if w.action_dim > 0:
        out.actions = fold_actions(actions, v, b, w.action_dim, device)
    if w.language_dim > 0:
        if isinstance(instruction, str):
            instruction = [instruction] * b
        out.lang = text_tokens(w, instruction, text_embed, text_mask, encoder, device)
    if w.goal_condition:
        out.goal = fold_goal(goal, v, b, device)
    return out


def conditioned_rollout(model, clip, cond: int, horizon: int, mode: str = "policy",
                        deterministic: bool = True, actions=None, instruction=None,
                        text_embed=None, text_mask=None, goal=None,
                        encoder: Optional[TextEncoder] = None):
    """`model.rollout` with the conditioning of `condition_inputs` (module docstring).
    Actions shorter than cond + horizon frames are extended with their last action."""
    inp = condition_inputs(model, clip, actions, instruction, text_embed, text_mask, goal, encoder)
    return model.rollout(inp.clip, cond, horizon, mode=mode, deterministic=deterministic,
                         actions=inp.actions, lang=inp.lang, goal=inp.goal)
