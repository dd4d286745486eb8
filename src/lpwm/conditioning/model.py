"""`LanguageWorldModel`: the LPWM world model with instructions embedded on the fly and the
language padding mask kept (paper Appendix "Language conditioning"; docs/conditioning.md).

`lpwm.models.build_model` returns it for configs with ``model.world.language_dim > 0``.
Everything else is `WorldModel`'s:

- ``compute_loss(batch, ...)``: a batch with ``instruction`` strings but no ``text_embed`` is
  embedded with the config's text encoder (``model.world.text_encoder``); the tokens travel with
  their padding mask (``batch.text_mask``) to the context module.
- ``rollout(..., lang=...)``: ``lang`` may be a string (one instruction for every clip), a list
  of B strings, a `TextTokens`, or a tensor [B, K, E] (every token real).

The text encoder is not a submodule: its weights stay out of the state dict and the optimizer.
"""
from __future__ import annotations

from dataclasses import replace

from lpwm.conditioning.helpers import fill_text, text_tokens
from lpwm.nn.tokens import TextTokens
from lpwm.world_model import WorldModel


def with_text_tokens(model, batch):
    """The batch with text embedded (`fill_text`) and ``text_embed`` a `TextTokens` carrying
    ``text_mask``, so that the mask reaches the context module."""
    w = model.cfg.world
    if w.language_dim <= 0:
        return batch
    batch = fill_text(batch, w)
    return replace(batch, text_embed=TextTokens(batch.text_embed, batch.text_mask))


def language_input(model, lang, batch_size: int, device):
    """``lang`` of a rollout as the context module takes it (see the module docstring)."""
    if lang is None or isinstance(lang, TextTokens):
        return lang
    if isinstance(lang, str):
        lang = [lang] * batch_size
    if isinstance(lang, (list, tuple)):
        return text_tokens(model.cfg.world, list(lang), device=device)
    return lang


class LanguageWorldModel(WorldModel):
    """`WorldModel` + on-the-fly instruction embedding and the padding mask (module docstring)."""

    def compute_loss(self, batch, loss_cfg, warmup: bool = False, deterministic: bool = False):
        return super().compute_loss(with_text_tokens(self, batch), loss_cfg, warmup=warmup,
                                    deterministic=deterministic)

    def rollout(self, clip, cond: int, horizon: int, mode: str = "policy",
                deterministic: bool = True, actions=None, lang=None, goal=None):
        lang = language_input(self, lang, clip.shape[0] // self.cfg.particles.n_views, clip.device)
        return super().rollout(clip, cond, horizon, mode=mode, deterministic=deterministic,
                               actions=actions, lang=lang, goal=goal)
