"""Typed values that flow between the parts of lpwm.

Shapes: B batch, T frames, V views, M particles, H x W images. Positions are (y, x) in [-1, 1].
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Optional

import torch


def _map(obj, fn):
    kwargs = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, torch.Tensor):
            v = fn(v)
        elif hasattr(v, "__dataclass_fields__") and hasattr(v, "to"):
            v = v.to_(fn) if hasattr(v, "to_") else v
        kwargs[f.name] = v
    return replace(obj, **kwargs)


@dataclass
class Batch:
    """A batch of training windows or episodes as the data side delivers it.

    frames: uint8 [B, T, V, H, W, 3] (channel-last, as stored); the model side converts with
        `Batch.images()` to float [B, T, V, 3, H, W] in [0, 1].
    actions: float [B, T, A]; action t acts on the transition t -> t+1.
    text_embed: float [B, K, E] token embeddings; text_mask: bool [B, K] (True = real token).
    instruction: list of B strings (kept for text encoders that embed on the fly).
    goal: uint8 [B, V, H, W, 3].
    done: bool [B, T], True at and after the last real frame of an episode (padding).
    valid: bool [B, T], False on padded frames.
    states: float [B, T, N, S] ground-truth object states where the data carries them (e.g. the
        generated balls' positions); evaluation only, never a model input.
    """

    frames: torch.Tensor
    actions: Optional[torch.Tensor] = None
    text_embed: Optional[torch.Tensor] = None
    text_mask: Optional[torch.Tensor] = None
    instruction: Optional[list] = None
    goal: Optional[torch.Tensor] = None
    done: Optional[torch.Tensor] = None
    valid: Optional[torch.Tensor] = None
    states: Optional[torch.Tensor] = None

    def to(self, device, non_blocking: bool = False) -> "Batch":
        return _map(self, lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> "Batch":
        return _map(self, lambda t: t.pin_memory())

    def images(self, dtype=torch.float32) -> torch.Tensor:
        """frames as float [B, T, V, 3, H, W] in [0, 1]."""
        return self.frames.permute(0, 1, 2, 5, 3, 4).to(dtype) / 255.0

    def goal_images(self, dtype=torch.float32) -> Optional[torch.Tensor]:
        """goal as float [B, V, 3, H, W] in [0, 1], or None."""
        if self.goal is None:
            return None
        return self.goal.permute(0, 1, 4, 2, 3).to(dtype) / 255.0
