"""Typed values that flow between the parts of lpwm.

Shapes: B batch, T frames, V views, M particles, H x W images. Positions are (y, x) in [-1, 1].
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from typing import ClassVar, Optional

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

    def to(self, device, non_blocking: bool = False) -> Batch:
        return _map(self, lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> Batch:
        return _map(self, lambda t: t.pin_memory())

    def images(self, dtype=torch.float32) -> torch.Tensor:
        """frames as float [B, T, V, 3, H, W] in [0, 1]."""
        return self.frames.permute(0, 1, 2, 5, 3, 4).to(dtype) / 255.0

    def goal_images(self, dtype=torch.float32) -> Optional[torch.Tensor]:
        """goal as float [B, V, 3, H, W] in [0, 1], or None."""
        if self.goal is None:
            return None
        return self.goal.permute(0, 1, 4, 2, 3).to(dtype) / 255.0


@dataclass
class ParticleState:
    """The particle state of B sequences of T frames, as the decoder, the context module, the
    dynamics module and rollouts take it: the particles z_fg = [z_p, z_s, z_d, z_t, z_f] and z_bg
    of paper Sec. 3 ("Deep Latent Particles") and Sec. 4 (docs/reference.md §2.3-2.6).

    With N particles per frame (M, or the L rendered ones where the decoder reads them) and the
    sizes d_obj, d_bg of the feature and background latents:

    - pos [B, T, N, 2]: keypoint positions (y, x) in image coordinates (the image spans [-1, 1]);
    - scale [B, T, N, 2]: glimpse scale logits; a glimpse's side as a fraction of the image is
      sigmoid(scale);
    - transp [B, T, N, 1]: transparency z_t in [0, 1] (1 opaque: it multiplies the glimpse's
      alpha);
    - depth [B, T, N, 1]: depth z_d; a particle's compositing importance is alpha *
      sigmoid(-depth), so smaller is nearer;
    - feat [B, T, N, d_obj]: appearance features (decoded to an RGBA glimpse);
    - bg [B, T, d_bg]: the background latent (no particle axis).

    The field order above is the canonical one (`FIELDS`). Views are folded into B (view
    inner). The decoder takes frames folded into the batch as well: fields [B*T, N, ·], bg
    [B*T, d_bg]. Indexing touches the leading (batch, time) axes of every field alike:
    ``state[:, lo:hi]`` slices time, ``state[:, t]`` takes one frame (no time axis; ``[:, None]``
    adds it back), ``state[:, lo:hi] = other`` writes frames in place.
    """

    pos: torch.Tensor
    scale: torch.Tensor
    transp: torch.Tensor
    depth: torch.Tensor
    feat: torch.Tensor
    bg: torch.Tensor

    FIELDS: ClassVar[tuple[str, ...]] = ("pos", "scale", "transp", "depth", "feat", "bg")
    PARTICLE_FIELDS: ClassVar[tuple[str, ...]] = FIELDS[:-1]  # the fields with a particle axis

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> ParticleState:
        """A new state with `fn` applied to every field (in the canonical order)."""
        return ParticleState(*(fn(getattr(self, f)) for f in self.FIELDS))

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """The fields in the canonical order."""
        return tuple(getattr(self, f) for f in self.FIELDS)

    def __getitem__(self, index) -> ParticleState:
        return self.map(lambda t: t[_leading(index)])

    def __setitem__(self, index, other: ParticleState) -> None:
        index = _leading(index)
        for f in self.FIELDS:
            getattr(self, f)[index] = getattr(other, f)

    @staticmethod
    def cat(states: Sequence[ParticleState], dim: int = 1) -> ParticleState:
        """Concatenation over time (dim 1, the default) or over the batch (dim 0)."""
        if dim not in (0, 1):
            raise ValueError(f"dim={dim}: ParticleState concatenates over the batch (0) or "
                             "time (1)")
        if not states:
            raise ValueError("ParticleState.cat: no states to concatenate")
        return ParticleState(*(torch.cat([getattr(s, f) for s in states], dim)
                               for f in ParticleState.FIELDS))

    @property
    def n_frames(self) -> int:
        """T, the length of the time axis (axis 1)."""
        return self.pos.shape[1]

    def detach(self) -> ParticleState:
        return self.map(torch.Tensor.detach)

    def to(self, device, non_blocking: bool = False) -> ParticleState:
        return self.map(lambda t: t.to(device, non_blocking=non_blocking))


def _leading(index):
    """An index of a `ParticleState`: at most two entries, for the batch and time axes (bg has
    no particle axis, so a third entry or an Ellipsis would index different axes of different
    fields). ``state[:, None]`` adds a time axis of length 1 to a single frame."""
    parts = index if isinstance(index, tuple) else (index,)
    if len(parts) > 2 or any(p is Ellipsis for p in parts):
        raise IndexError(f"ParticleState index {index!r}: index the batch and time axes only, "
                         "e.g. state[:, lo:hi]")
    return index
