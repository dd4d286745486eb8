"""DLPv3 particle attention ("interaction encoder"; paper Appendix "Encoder", docs/reference.md §2.5).

Per frame, the particle tokens, one background token and one image-context token attend to each
other; heads on the outputs give the depth posterior, a residual and log-variance for the
appearance features, and the same for the background.

Discovered from the reference fixtures (documented because the spec is silent on it): the
encoder's token projection takes a 1-d "score" input equal to V(z)/15 - 1, where V(z) is the
filtering score of docs/reference.md §2.3; its inputs are concatenated in the order
xy, scale, features, transparency, score (then origin when the particle grid is kept).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from lpwm.config import ParticleConfig
from lpwm.nn.cnn import CNNEncoder
from lpwm.nn.layers import RMSNorm, mlp2
from lpwm.nn.tokens import ParticleTokenProjection
from lpwm.particles.spatial import run_cnn


class SelfAttention(nn.Module):
    """Multi-head self-attention without biases (reference names query/key/value/proj)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(dim, dim, bias=False)
        self.key = nn.Linear(dim, dim, bias=False)
        self.value = nn.Linear(dim, dim, bias=False)
        self.proj = nn.Linear(dim, dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, t, d = x.shape

        def split(z):
            return z.reshape(n, t, self.heads, d // self.heads).transpose(1, 2)

        o = F.scaled_dot_product_attention(split(self.query(x)), split(self.key(x)), split(self.value(x)))
        return self.proj(o.transpose(1, 2).reshape(n, t, d))


class _MLP(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.fc_1 = nn.Linear(dim, 4 * dim)
        self.proj = nn.Linear(4 * dim, dim)

    def forward(self, x):
        return self.proj(F.gelu(self.fc_1(x)))


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.ln1 = RMSNorm(dim)
        self.ln2 = RMSNorm(dim)
        self.attn = SelfAttention(dim, heads)
        self.mlp = _MLP(dim)

    def forward(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class TokenTransformer(nn.Module):
    """Pre-norm transformer over a set of tokens [N, K, D] -> [N, K, D] (no dropout: the reference
    hard-codes 0 here); one learned additive position vector shared by all tokens."""

    def __init__(self, dim: int, layers: int, heads: int):
        super().__init__()
        self.pos_emb = nn.Parameter(torch.zeros(1, 1, dim))
        self.blocks = nn.ModuleList(_Block(dim, heads) for _ in range(layers))
        self.ln_f = RMSNorm(dim)
        self.head = nn.Linear(dim, dim, bias=False)

    def forward(self, x):
        x = x + self.pos_emb
        for b in self.blocks:
            x = b(x)
        return self.head(self.ln_f(x))


class AttentionHeads(nn.Module):
    """Depth (μ, logvar), feature residual (Δμ, logvar) and bg residual (Δμ, logvar)."""

    def __init__(self, dim: int, feat_dim: int, bg_dim: int):
        super().__init__()
        self.depth_head = mlp2(dim, dim, 2)
        self.features_head = mlp2(dim, dim, 2 * feat_dim)
        self.bg_backbone = nn.Sequential(nn.Linear(dim, dim), nn.GELU())
        self.bg_features_head = nn.Linear(dim, 2 * bg_dim)
        nn.init.zeros_(self.features_head[2].weight)
        nn.init.zeros_(self.bg_features_head.weight)
        with torch.no_grad():
            self.features_head[2].bias.zero_()
            self.features_head[2].bias[feat_dim:] = math.log(0.001 ** 2)
            self.bg_features_head.bias.zero_()
            self.bg_features_head.bias[bg_dim:] = math.log(0.001 ** 2)

    def forward(self, fg: torch.Tensor, bg: torch.Tensor):
        """fg [N, K, D], bg [N, D] -> six float32 tensors (float32 under bf16 autocast too)."""
        d = self.depth_head(fg).float()
        f = self.features_head(fg).float()
        b = self.bg_features_head(self.bg_backbone(bg)).float()
        fd, bd = f.shape[-1] // 2, b.shape[-1] // 2
        return d[..., :1], d[..., 1:], f[..., :fd], f[..., fd:], b[..., :bd], b[..., bd:]


class ParticleAttentionEncoder(nn.Module):
    """Particle attention of one frame (reference `ParticleInteractionEncoder`).

    forward(x [N,C,H,W], pos, scale, feat, transp, score [N,K,·], origin (patch centres) [K,2] or None,
    bg_mu [N,d_bg]) -> dict(depth_mu, depth_logvar [N,K,1], feat_delta, feat_logvar [N,K,d_obj],
    bg_delta, bg_logvar [N,d_bg]).

    `per_particle_embed` (LPWM, K = M) gives each particle its own learned embedding; single-
    image DLP (K = L after filtering) shares one.
    """

    def __init__(self, cfg: ParticleConfig, n_tokens: int, per_particle_embed: bool, with_origin: bool):
        super().__init__()
        d = cfg.mlp_hidden_dim
        std = cfg.embed_init_std
        self.ctx_embeddings = nn.Parameter(torch.randn(1, 1, 1, d) * std)
        self.bg_embeddings = nn.Parameter(torch.randn(1, 1, 1, d) * std)
        self.particle_embeddings = nn.Parameter(
            torch.randn(1, 1, n_tokens if per_particle_embed else 1, d) * std)
        self.ctx_cnn_enc = CNNEncoder(cfg.channels, cfg.bg_base_ch, cfg.bg_ch_mult,
                                      cfg.bg_final_cnn_ch, pad_mode=cfg.pad_mode, **cfg.cnn_blocks())
        cells = cfg.bg_map_side ** 2
        # the image-context token: a 1x1 conv to D_e/(h*w) channels when D_e is a multiple of the
        # map's cells, else the flattened map through a two-layer MLP (the reference's rule)
        if d % cells == 0:
            self.to_latent = nn.Conv2d(cfg.bg_final_cnn_ch, d // cells, 1)
            self.to_latent_lin = None
        else:
            self.to_latent = None
            self.to_latent_lin = mlp2(cfg.bg_final_cnn_ch * cells, d, d)
        self.basic_particle_proj = ParticleTokenProjection(
            cfg.feat_dim, cfg.bg_feat_dim, d, d, depth=False, score=True, origin=with_origin,
            order="attributes", mask_inputs=True, mask_init_std=0.2)
        self.pte = TokenTransformer(d, cfg.enc_layers, cfg.enc_heads)
        self.particle_decoder = AttentionHeads(d, cfg.feat_dim, cfg.bg_feat_dim)
        self.n_views = cfg.n_views
        if cfg.n_views > 1:
            self.view_embeddings = nn.Parameter(torch.randn(1, 1, cfg.n_views, 1, d) * std)

    def forward(self, x, pos, scale, feat, transp, score, origin, bg_mu, n_frames: int = 1):
        """With V > 1 views the N = B*V*F images are ordered (scene, view, frame) and the
        attention spans the tokens of all views of a frame, each view with its embedding."""
        k = pos.shape[1]
        pt = self.basic_particle_proj(pos, scale, feat, transp=transp, origin=origin, score=score)
        bt = self.basic_particle_proj.project_bg(bg_mu)
        ctx = run_cnn(self.ctx_cnn_enc, x)
        ctx = (self.to_latent(ctx).flatten(1) if self.to_latent is not None
               else self.to_latent_lin(ctx.flatten(1)))
        tokens = torch.cat([pt + self.particle_embeddings[0], (bt + self.bg_embeddings[0, 0])[:, None],
                            (ctx + self.ctx_embeddings[0, 0])[:, None]], 1)
        if self.n_views > 1:
            v, f = self.n_views, n_frames
            t = tokens.reshape(-1, v, f, *tokens.shape[1:])  # [B, V, F, K+2, D]
            t = t + self.view_embeddings[0, 0][None, :, None]
            b = t.shape[0]
            t = t.transpose(1, 2).reshape(b * f, v * (k + 2), -1)
            out = self.pte(t).reshape(b, f, v, k + 2, -1).transpose(1, 2).reshape(tokens.shape)
        else:
            out = self.pte(tokens)
        dm, dl, fd, fl, bd, bl = self.particle_decoder(out[:, :k], out[:, k])
        return dict(depth_mu=dm, depth_logvar=dl, feat_delta=fd, feat_logvar=fl, bg_delta=bd, bg_logvar=bl)
