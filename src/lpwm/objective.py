"""The static and dynamic ELBO of DLPv3 / LPWM (paper Appendix "Loss"; docs/reference.md §4).

`elbo(out, x, cfg)` turns a `WorldOutput` and the target frames into (loss, logs). The terms and
their scalings follow the reference exactly (docs/reference.md §4): masked Gaussian KLs with the
sampled transparency as mask, an unmasked closed-form Beta KL, the (Σ z_t)² regulariser on the
static frames, the dynamics KL against the teacher-forced prior, the context KL between the
inverse-dynamics posterior and the latent policy, and the loss scale 0.1 ('mse') / 0.01 ('vgg')
times 1/(T+1).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Optional

import torch

from lpwm.config import LossConfig, ParticleConfig
from lpwm.particles.decoder import to_model_pixels


def kl_gauss(mu_q, logvar_q, mu_p, logvar_p) -> torch.Tensor:
    """Diagonal Gaussian KL per component (no reduction)."""
    return -0.5 * (1 + logvar_q - logvar_p - torch.exp(logvar_q - logvar_p)
                   - (mu_q - mu_p) ** 2 * torch.exp(-logvar_p))


def kl_beta(a, b, a0, b0, eps: float = 1e-5) -> torch.Tensor:
    """Closed-form KL(Beta(a, b) || Beta(a0, b0)) with eps inside every lgamma/digamma."""
    lg, dg = torch.lgamma, torch.digamma
    a0 = torch.as_tensor(a0, dtype=a.dtype, device=a.device)
    b0 = torch.as_tensor(b0, dtype=a.dtype, device=a.device)
    log_b_prior = lg(a0 + eps) + lg(b0 + eps) - lg(a0 + b0 + eps)
    log_b_post = lg(a + eps) + lg(b + eps) - lg(a + b + eps)
    return (log_b_prior - log_b_post + (a - a0) * dg(a + eps) + (b - b0) * dg(b + eps)
            + (a0 - a + b0 - b) * dg(a + b + eps))


def chamfer(anchor: torch.Tensor, kp: torch.Tensor) -> torch.Tensor:
    """Symmetric Chamfer term of the anchor KL: anchor [N, L, 2], kp [N, M, 2] -> [N]."""
    d = 0.5 * ((anchor[:, :, None] - kp[:, None]) ** 2).sum(-1)  # [N, L, M]
    return d.min(1).values.sum(-1) + d.min(2).values.sum(-1)


def _frame_weights(valid: Optional[torch.Tensor], n_frames: int, batch: int, device, dtype):
    """Per-frame weights [B, F] and the normaliser ν: with a validity mask, w_t = v_t / Σ v
    (ν = 1); without, w_t = 1 and ν = 1/F."""
    if valid is None:
        return torch.ones(batch, n_frames, device=device, dtype=dtype), 1.0 / n_frames
    v = valid.to(dtype)
    return v / v.sum(1, keepdim=True).clamp_min(1.0), 1.0


def reconstruction_error(x: torch.Tensor, rec: torch.Tensor, cfg: LossConfig,
                         perceptual: Optional[Callable] = None,
                         signed: bool = False) -> torch.Tensor:
    """Per-frame reconstruction error [B, F] of x, rec [B, F, C, H, W]: the summed squared
    error, plus 0.1 * C*H*W * the perceptual distance with ``cfg.recon == 'vgg'``.

    signed: x and rec are in [-1, 1] (``normalize_rgb``); the squared error is taken there, as
    the reference does, and the perceptual distance (which reads [0, 1]) gets (t + 1) / 2.
    """
    b, f = x.shape[:2]
    sse = ((x - rec) ** 2).reshape(b, f, -1).sum(-1)
    if cfg.recon == "vgg":
        if perceptual is None:
            raise ValueError("loss.recon='vgg' needs a perceptual distance (loss.vgg_weights)")
        c, h, w = x.shape[-3:]
        px, pr = ((x + 1) / 2, (rec + 1) / 2) if signed else (x, rec)
        sse = sse + 0.1 * c * h * w * perceptual(px.flatten(0, 1), pr.flatten(0, 1)).reshape(b, f)
    return sse


def dynamic_frames(n_s: int, f: int, detached: bool) -> Optional[tuple[slice, slice]]:
    """The frames of the dynamics and context KL terms for clips of f frames whose first n_s
    are static: (posterior frames, prior indices), frames n..f-1 against the priors n-1..f-2,
    from n = n_s, or from n = 1 with ``loss.dyn_detached`` (which pairs them with detached
    posteriors); None when there is no such term."""
    n = 1 if detached and f > 1 else n_s
    return (slice(n, f), slice(n - 1, f - 1)) if n < f else None


def elbo(out, x: torch.Tensor, pcfg: ParticleConfig, cfg: LossConfig, warmup: bool = False,
         valid: Optional[torch.Tensor] = None,
         perceptual: Optional[Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = None
         ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The training objective.

    out: `lpwm.world_model.WorldOutput` for B clips of F frames (F = 1 for single-image DLP).
    x: target frames [B, F, C, H, W] in [0, 1] (compared in [-1, 1], as 2x - 1, with
    ``pcfg.normalize_rgb``, where the decoder renders). valid: optional [B, F] mask of real frames
    (episode padding is False), used when cfg.use_done_mask and not warmup.
    perceptual: (x [N,C,H,W], rec) -> per-image distance [N], for cfg.recon == 'vgg'.
    Returns (loss, logs); logs are detached scalars named as the reference's loss dict.
    """
    enc, rec = out.post, out.rec  # particle fields [B, F, K, ·]
    x = to_model_pixels(x, pcfg.normalize_rgb)
    b, f = x.shape[:2]
    dynamic = out.dyn is not None
    n_s = cfg.n_static_frames if not warmup else max(f - 2, 1)
    n_s = min(n_s, f)
    use_mask = dynamic and cfg.use_done_mask and valid is not None and not warmup
    fw, nu = _frame_weights(valid if use_mask else None, f, b, x.device, x.dtype)
    if not dynamic:
        nu = 1.0

    def per_frame(t: torch.Tensor) -> torch.Tensor:  # [B, F, ...] -> [B, F] sums
        return t.reshape(b, t.shape[1], -1).sum(-1)

    def static_sum(t: torch.Tensor) -> torch.Tensor:
        return (per_frame(t[:, :n_s]) * fw[:, :n_s]).sum(1).mean() if use_mask else per_frame(t[:, :n_s]).sum(1).mean()

    # reconstruction
    sse = reconstruction_error(x, rec, cfg, perceptual, signed=pcfg.normalize_rgb)  # [B, F]
    frame_w = torch.ones_like(sse)
    frame_w[:, n_s:] = cfg.beta_dyn_rec
    loss_rec = ((sse * frame_w * fw).sum(1) if use_mask else (sse * frame_w).sum(1)).mean()

    w = enc.z_transp  # [B, F, K, 1], not detached
    zeros = torch.zeros_like(enc.offset_mu)
    lv_off = torch.full_like(enc.offset_mu, 2 * math.log(pcfg.offset_std))
    kl_off = static_sum(w * kl_gauss(enc.offset_mu, enc.offset_logvar, zeros, lv_off))
    if out.chamfer_kp is not None:
        ch = out.chamfer_kp[:, :n_s].sum(1).mean()
        kl_kp = 0.5 * cfg.kl_balance * ch + kl_off
    else:
        kl_kp = kl_off
    mu_s = math.log(0.75 * pcfg.anchor_s / (1 - 0.75 * pcfg.anchor_s + 1e-5))
    kl_scale = static_sum(w * kl_gauss(enc.scale_mu, enc.scale_logvar, torch.full_like(enc.scale_mu, mu_s),
                                       torch.full_like(enc.scale_mu, 2 * math.log(pcfg.scale_std))))
    kl_depth = static_sum(w * kl_gauss(enc.depth_mu, enc.depth_logvar, torch.zeros_like(enc.depth_mu),
                                       torch.zeros_like(enc.depth_mu)))
    kl_obj_on = static_sum(kl_beta(enc.transp_a, enc.transp_b, pcfg.obj_on_alpha, pcfg.obj_on_beta))
    kl_feat = static_sum(w * kl_gauss(enc.feat_mu, enc.feat_logvar, torch.zeros_like(enc.feat_mu),
                                      torch.zeros_like(enc.feat_mu)))
    kl_feat = kl_feat + static_sum(kl_gauss(enc.bg_mu, enc.bg_logvar, torch.zeros_like(enc.bg_mu),
                                            torch.zeros_like(enc.bg_mu)))
    kl = kl_kp + kl_scale + kl_obj_on + kl_depth + cfg.kl_balance * kl_feat
    z_sum = w.reshape(b, f, -1).sum(-1)  # [B, F]
    if cfg.obj_reg == "reference":
        reg = z_sum[:, :n_s] ** 2
    else:
        reg = (w.reshape(b, f, -1) ** 2).sum(-1)[:, :n_s]
    obj_reg = ((reg * fw[:, :n_s]).sum(1) if use_mask else reg.sum(1)).mean()

    logs: dict[str, torch.Tensor] = {}
    kl_dyn = kl_ctx = x.new_zeros(())
    # with cfg.dyn_detached (the static stage of training) the dynamics and context learn on
    # frames 1..T against detached posteriors while the static ELBO holds for every frame
    frames = dynamic_frames(n_s, f, cfg.dyn_detached) if dynamic else None
    if frames is not None:
        d, ctx = out.dyn, out.ctx
        sl, dl = frames
        if cfg.dyn_detached:
            enc = enc.map(torch.Tensor.detach)
        wt = enc.z_transp[:, sl]
        if not cfg.dyn_kl_transp_grad:
            wt = wt.detach()

        def dyn_sum(t: torch.Tensor) -> torch.Tensor:  # [B, T', ...] -> scalar / B
            s = per_frame(t)
            return (s * fw[:, sl]).sum() / b if use_mask else s.sum() / b

        kp_d = dyn_sum(wt * kl_gauss(enc.pos_mu[:, sl], enc.offset_logvar[:, sl],
                                     d.pos_mu[:, dl], d.pos_logvar[:, dl]))
        sc_d = dyn_sum(wt * kl_gauss(enc.scale_mu[:, sl], enc.scale_logvar[:, sl],
                                     d.scale_mu[:, dl], d.scale_logvar[:, dl]))
        de_d = dyn_sum(wt * kl_gauss(enc.depth_mu[:, sl], enc.depth_logvar[:, sl],
                                     d.depth_mu[:, dl], d.depth_logvar[:, dl]))
        fe_d = dyn_sum(wt * kl_gauss(enc.feat_mu[:, sl], enc.feat_logvar[:, sl],
                                     d.feat_mu[:, dl], d.feat_logvar[:, dl]))
        ob_d = dyn_sum(kl_beta(enc.transp_a[:, sl], enc.transp_b[:, sl],
                               d.transp_a[:, dl, :, None], d.transp_b[:, dl, :, None]))
        bg_d = dyn_sum(kl_gauss(enc.bg_mu[:, sl], enc.bg_logvar[:, sl], d.bg_mu[:, dl], d.bg_logvar[:, dl]))
        kl_dyn = kp_d + sc_d + de_d + fe_d + ob_d + bg_d
        kl_ctx = dyn_sum(kl_gauss(ctx.post_mu[:, sl], ctx.post_logvar[:, sl],
                                  ctx.prior_mu[:, dl], ctx.prior_logvar[:, dl]))
        logs.update(loss_kl_kp_dyn=kp_d, loss_kl_scale_dyn=sc_d, loss_kl_depth_dyn=de_d,
                    loss_kl_feat_dyn=fe_d, loss_kl_obj_on_dyn=ob_d, loss_kl_score_dyn=x.new_zeros(()))
    scale = 0.1 if cfg.recon == "mse" else 0.01
    loss = scale * nu * (cfg.beta_rec * loss_rec + cfg.beta_kl * kl
                         + cfg.beta_dyn * (kl_dyn + cfg.ctx_kl_scale * kl_ctx) + cfg.beta_obj * obj_reg)
    with torch.no_grad():
        mse = ((rec - x) ** 2).mean()
        logs.update(loss=loss, psnr=-10 * torch.log10(mse), kl=kl, kl_dyn=kl_dyn, loss_rec=loss_rec,
                    obj_on_l1=z_sum.mean(), loss_kl_kp=kl_kp, loss_kl_feat=kl_feat,
                    loss_kl_obj_on=kl_obj_on, loss_kl_scale=kl_scale, loss_kl_depth=kl_depth,
                    loss_kl_context=kl_ctx, loss_obj_reg=obj_reg)
        logs = {k: v.detach() for k, v in logs.items()}
    return loss, logs
