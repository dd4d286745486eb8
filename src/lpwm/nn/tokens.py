"""Particle attribute projection: one token per particle (paper Sec. 3.2 "particle tokens";
docs/reference.md §2.5, 3.1, 3.2).

Each attribute of a particle goes through its own small MLP

    Linear(d_attr, hidden) -> RMSNorm -> GELU -> Linear(hidden, base_dim=32)

and the 32-d pieces are concatenated and mixed by

    Linear(n_attr * 32, hidden) -> RMSNorm -> GELU -> Linear(hidden, out_dim).

The reference has two classes with this structure that differ only in which attributes they
take and in the order of the concatenation; `ParticleTokenProjection` covers both with flags:

- ``order="attributes"`` (reference `ParticleAttributesProjection`, used by the encoder's
  particle attention and by the context module): xy, scale, features, transparency, depth,
  score, origin.
- ``order="features"`` (reference `ParticleFeatureProjection`, used by the dynamics module):
  xy, scale, transparency, depth, features, score, origin.

Attributes that are switched off are skipped in the concatenation. The encoder's particle
attention uses ``depth=False, score=True``; context and dynamics use ``depth=True, score=False``.

Inactive particles. With ``mask_inputs=True`` a particle whose transparency is not above
``threshold`` (z_t <= 0.2, a hard gate) has its position, scale, features, depth and origin
inputs replaced by learned vectors (``xy_mask``, ``scale_mask``, ``features_mask``,
``depth_mask``, ``orig_mask``). The transparency itself and the score are never replaced.

Origin. The 4-d origin input is (origin_y, origin_x, pos_y - origin_y, pos_x - origin_x): the
particle's patch centre followed by the particle's offset from it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import nn

from lpwm.nn.layers import norm_mlp

_ORDERS = {
    "attributes": ("xy", "scale", "features", "obj_on", "depth", "score", "origin"),
    "features": ("xy", "scale", "obj_on", "depth", "features", "score", "origin"),
}


def patch_origins(image_size: int, patch_size: int) -> torch.Tensor:
    """Particle origins for the origin input: the patch centres (y, x) in [-1, 1], row-major,
    [M, 2] with M = (image_size / patch_size)^2 (centre pixel = top-left + patch_size // 2)."""
    idx = torch.arange(0, image_size, patch_size, dtype=torch.float32) + patch_size // 2
    yy, xx = torch.meshgrid(idx, idx, indexing="ij")
    return torch.stack([yy, xx], dim=-1).reshape(-1, 2) / (image_size - 1) * 2 - 1


class ParticleTokenProjection(nn.Module):
    """Project particle attributes (and optionally the background latent) to tokens.

    Args:
        feat_dim: d_obj, size of the particle appearance features.
        bg_feat_dim: d_bg; 0 builds no background projection.
        hidden_dim: width of every hidden layer.
        out_dim: token width.
        base_dim: width of each attribute's piece before concatenation (32 in the reference).
        depth, obj_on, score, origin: which optional attributes are inputs. ``obj_on`` is the
            transparency z_t; it is required for ``mask_inputs``.
        order: "attributes" or "features", the concatenation order (module docstring).
        mask_inputs: replace the inputs of inactive particles by learned vectors.
        mask_init_std: std of the random init of ``features_mask`` and ``depth_mask``
            (0.2 in `ParticleAttributesProjection`, the embedding std 0.02 in the dynamics).
        threshold: a particle is active where z_t > threshold.

    Parameter names follow the reference (``xy_projection.0.weight``, ``xy_mask``, ...), with
    the background MLP always called ``bg_projection``.
    """

    def __init__(self, feat_dim: int, bg_feat_dim: int, hidden_dim: int, out_dim: int,
                 base_dim: int = 32, depth: bool = True, obj_on: bool = True, score: bool = False,
                 origin: bool = True, order: str = "attributes", mask_inputs: bool = True,
                 mask_init_std: float = 0.2, threshold: float = 0.2):
        super().__init__()
        if order not in _ORDERS:
            raise ValueError(f"order={order!r}: expected one of {sorted(_ORDERS)}")
        if mask_inputs and not obj_on:
            raise ValueError("mask_inputs needs the transparency input (obj_on=True)")
        enabled = {"xy": True, "scale": True, "features": True, "obj_on": obj_on, "depth": depth,
                   "score": score, "origin": origin}
        self.attributes = tuple(a for a in _ORDERS[order] if enabled[a])
        self.mask_inputs = mask_inputs
        self.threshold = threshold
        in_dims = {"xy": 2, "scale": 2, "features": feat_dim, "obj_on": 1, "depth": 1,
                   "score": 1, "origin": 4}
        for a in self.attributes:
            setattr(self, f"{a}_projection", norm_mlp(in_dims[a], hidden_dim, base_dim))
        self.particle_projection = norm_mlp(base_dim * len(self.attributes), hidden_dim, out_dim)
        self.bg_projection = norm_mlp(bg_feat_dim, hidden_dim, out_dim) if bg_feat_dim > 0 else None
        if mask_inputs:
            self.xy_mask = nn.Parameter(torch.full((2,), 2.0))
            self.scale_mask = nn.Parameter(torch.full((2,), 0.1))
            self.features_mask = nn.Parameter(mask_init_std * torch.randn(feat_dim))
            if depth:
                self.depth_mask = nn.Parameter(mask_init_std * torch.randn(1))
            if origin:
                self.orig_mask = nn.Parameter(torch.full((4,), 2.0))

    def forward(self, pos: torch.Tensor, scale: torch.Tensor, feat: torch.Tensor,
                transp: Optional[torch.Tensor] = None, depth: Optional[torch.Tensor] = None,
                origin: Optional[torch.Tensor] = None,
                score: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Particle tokens.

        pos, scale: [..., M, 2]; feat: [..., M, d_obj]; transp, depth, score: [..., M, 1];
        origin: the patch centres, broadcastable to [..., M, 2]. Every enabled attribute must be
        given. Returns [..., M, out_dim].
        """
        inputs = {"xy": pos, "scale": scale, "features": feat, "obj_on": transp, "depth": depth,
                  "score": score}
        if "origin" in self.attributes:
            if origin is None:
                raise ValueError("this projection was built with origin=True: pass origin")
            origin = origin.expand_as(pos)
            inputs["origin"] = torch.cat([origin, pos - origin], dim=-1)
        if self.mask_inputs:
            active = transp > self.threshold  # [..., M, 1]
            for a, mask_name in (("xy", "xy_mask"), ("scale", "scale_mask"),
                                 ("features", "features_mask"), ("depth", "depth_mask"),
                                 ("origin", "orig_mask")):
                if a in self.attributes:
                    inputs[a] = torch.where(active, inputs[a], getattr(self, mask_name))
        pieces = []
        for a in self.attributes:
            if inputs[a] is None:
                raise ValueError(f"this projection was built with the input {a!r}: pass it")
            pieces.append(getattr(self, f"{a}_projection")(inputs[a]))
        return self.particle_projection(torch.cat(pieces, dim=-1))

    def project_bg(self, bg: torch.Tensor) -> torch.Tensor:
        """Background token: bg [..., d_bg] -> [..., out_dim]."""
        if self.bg_projection is None:
            raise ValueError("this projection was built without a background (bg_feat_dim=0)")
        return self.bg_projection(bg)


@dataclass
class TextTokens:
    """Token embeddings of B instructions: ``embed`` float [B, K, E] and ``mask`` bool [B, K]
    (True = a real token, False = padding; None = every token is real).

    The context module takes it wherever it takes ``lang`` (paper Appendix "Language
    conditioning"); `lpwm.conditioning.text` encoders return it. ``float``/``to`` mirror the
    tensor methods so that it can travel in `lpwm.types.Batch.text_embed`.
    """

    embed: torch.Tensor
    mask: Optional[torch.Tensor] = None

    @property
    def shape(self) -> torch.Size:
        return self.embed.shape

    def float(self) -> TextTokens:
        return TextTokens(self.embed.float(), self.mask)

    def to(self, *args, **kwargs) -> TextTokens:
        embed = self.embed.to(*args, **kwargs)
        mask = None if self.mask is None else self.mask.to(embed.device)
        return TextTokens(embed, mask)


def split_text(lang, lang_mask: Optional[torch.Tensor] = None
               ) -> tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
    """(embed [B, K, E], mask [B, K] bool or None) from a tensor, a `TextTokens` or None; an
    explicit ``lang_mask`` wins over the one a `TextTokens` carries."""
    if lang is None:
        return None, None
    if isinstance(lang, TextTokens):
        return lang.embed, (lang.mask if lang_mask is None else lang_mask)
    return lang, lang_mask


class TokenPool(nn.Module):
    """Pool the N tokens of a frame to one (the paper's global-latent-action ablation,
    Appendix "Ablation Analysis"): x [..., N, D] -> [..., 1, D].

    mode "mean": the average token. mode "attn": attention pooling with one learned query,
    w = softmax_n(<W_k x_n, q> / sqrt(D)), pooled = sum_n w_n x_n.
    """

    def __init__(self, mode: str, dim: int, init_std: float = 0.02):
        super().__init__()
        if mode not in ("mean", "attn"):
            raise ValueError(f"TokenPool mode={mode!r}: expected 'mean' or 'attn'")
        self.mode = mode
        if mode == "attn":
            self.query = nn.Parameter(init_std * torch.randn(dim))
            self.key = nn.Linear(dim, dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "mean":
            return x.mean(dim=-2, keepdim=True)
        logits = self.key(x) @ self.query / x.shape[-1] ** 0.5  # [..., N]
        w = torch.softmax(logits, dim=-1).unsqueeze(-1)
        return (w * x).sum(dim=-2, keepdim=True)
