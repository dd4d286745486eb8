"""The presets written in code: the LPWM and DLP sizes, the benchmark configuration and the DVAE
baseline's (registered in `lpwm.presets.PRESETS`; the paper's per-dataset presets come from
JSON files, `lpwm.presets.paper_preset`).
"""
from __future__ import annotations

import typing

from lpwm.config import (
    DataConfig,
    LossConfig,
    LpwmConfig,
    ModelConfig,
    ParticleConfig,
    TrainConfig,
    WorldConfig,
)


def _tiny() -> LpwmConfig:
    """Trains on a 2-core CPU in minutes (docs/training.md, "The default recipe"): 32x32 frames,
    M = 64 proposals (4x4 patches) of which the L = 12 most certain are rendered, 8-px glimpses
    decoded from 8x8, a background latent that is a coarse 8x8 map of 3 channels (each cell
    4x4 px; `bg_latent="map"`) decoded with two upsampling levels, D = 64, T = 4 (clips of 5
    frames), a residual dynamics prior; trained on batches of 4 clips with a static stage over
    the first half of the run (its steps or train.max_minutes, `train.static_share`; the
    dynamics learns on detached particles meanwhile), a dynamics KL whose transparency weight
    passes no gradient (`loss.dyn_kl_transp_grad=False`: particles do not switch off to avoid it), a
    transparency warm-up of 100, PyTorch's default initialisation, a learning rate that
    falls to 0 over the last fifth of the run (steps or train.max_minutes), and CNNs that keep
    every activation for backward (`train.cnn_memory=keep`: about a tenth less time per step
    than "lean" at this size, where memory is small; the same gradients). Pair it with
    `lpwm data make sprites --size 32` or any other 32x32 data."""
    p = ParticleConfig(image_size=32, patch_size=4, n_particles=64, n_render=12, anchor_s=0.25,
                       feat_dim=4, bg_latent="map", bg_feat_dim=192, obj_res_from_fc=8,
                       obj_base_ch=16, obj_final_cnn_ch=16, bg_base_ch=16, bg_final_cnn_ch=16,
                       bg_res_from_fc=8, mlp_hidden_dim=128, obj_ch_mult=(1, 2),
                       obj_ch_mult_prior=(1,), bg_ch_mult=(1, 2, 2), init="torch")
    w = WorldConfig(horizon=4, dim=64, ctx_layers=1, ctx_heads=2, dyn_layers=2, dyn_heads=2,
                    prior_residual=True)
    return LpwmConfig(model=ModelConfig(particles=p, world=w),
                      loss=LossConfig(beta_kl=0.08, beta_dyn=0.2, beta_obj=0.08,
                                      dyn_kl_transp_grad=False),
                      data=DataConfig(batch_size=4),
                      train=TrainConfig(steps=2000, lr=1e-3, log_every=10, ckpt_every=200,
                                        static_share=0.5, static_dynamics=True,
                                        transparency_warmup=100, lr_decay=0.2,
                                        cnn_memory="keep"))


def _tiny_v1() -> LpwmConfig:
    """The tiny preset of lpwm before its default recipe: the architecture of
    "tiny-reference" trained at Adam 1e-3 with the reference's initialisation and no warm-ups
    or static stage. The shipped demo weights, the test models and the measured commands of
    docs/policy.md and docs/conditioning.md use it."""
    cfg = _tiny_reference()
    cfg.train.lr = 1e-3
    return cfg


def _tiny_reference() -> LpwmConfig:
    """The tiny sizes with the reference's architecture choices and training recipe: M = 16
    proposals (8x8 patches), L = 6 rendered, the deep plain GroupNorm CNNs of the paper's configs
    (background widths (1, 1, 2, 2), glimpse decoder from 4x4), 4-d latents, the reference's initialisation, Adam at
    8e-5, no warm-ups or static stage (docs/reference.md, "Training recipe")."""
    p = ParticleConfig(image_size=32, patch_size=8, n_particles=16, n_render=6, anchor_s=0.25,
                       feat_dim=4, bg_feat_dim=4, obj_res_from_fc=4, obj_base_ch=16,
                       obj_final_cnn_ch=16, bg_base_ch=16, bg_final_cnn_ch=16, mlp_hidden_dim=64,
                       obj_ch_mult=(1, 2, 2), obj_ch_mult_prior=(1, 2), bg_ch_mult=(1, 1, 2, 2))
    w = WorldConfig(horizon=4, dim=64, ctx_layers=1, ctx_heads=2, dyn_layers=2, dyn_heads=2)
    return LpwmConfig(model=ModelConfig(particles=p, world=w),
                      loss=LossConfig(beta_kl=0.08, beta_dyn=0.2, beta_obj=0.08),
                      data=DataConfig(batch_size=8),
                      train=TrainConfig(steps=2000, lr=8e-5, log_every=10, ckpt_every=200))


def _single_image(cfg: LpwmConfig) -> LpwmConfig:
    """The same particles as single-image DLPv3 (horizon 1: frames are independent images)."""
    cfg.model.world.horizon = 1
    cfg.data.batch_size = 16
    return cfg


def _tiny_dlp() -> LpwmConfig:
    return _single_image(_tiny())


def _small_sizes(cfg: LpwmConfig) -> LpwmConfig:
    """A tiny preset grown to 64x64 frames: M = 64 proposals (8x8 patches), L = 12 rendered,
    16-px glimpses, D = 128 with two context layers, Adam at 3e-4."""
    p = cfg.model.particles
    p.image_size, p.patch_size, p.n_particles, p.n_render = 64, 8, 64, 12
    p.mlp_hidden_dim = 128
    cfg.model.world.dim, cfg.model.world.ctx_heads, cfg.model.world.dyn_heads = 128, 4, 4
    cfg.model.world.ctx_layers = 2
    return cfg


def _small() -> LpwmConfig:
    """64x64 frames with the default recipe of "tiny" (docs/training.md): M = 64 proposals
    (8x8 patches), L = 12 rendered, 16-px glimpses decoded from 8x8, the background decoded
    from 16x16 with two upsampling levels, D = 128: a laptop-CPU hour or a GPU."""
    cfg = _small_sizes(_tiny())
    p = cfg.model.particles
    p.obj_ch_mult_prior = (1, 2)
    # the background of the recipe before the map latent (not yet measured at 64x64): a 16-d
    # vector decoded from 16x16 with two upsampling levels
    p.bg_latent, p.bg_feat_dim, p.bg_res_from_fc, p.bg_ch_mult = "vector", 16, 16, (1, 2, 2)
    cfg.train.lr = 5e-4
    return cfg


def _small_reference() -> LpwmConfig:
    """"small" with the reference's architecture choices and training recipe (as
    "tiny-reference")."""
    return _small_sizes(_tiny_reference())


def _small_dlp() -> LpwmConfig:
    return _single_image(_small())


def _bench_small() -> LpwmConfig:
    """The project's benchmark configuration (benchmarks/, docs/performance.md; about 7.0M parameters)."""
    p = ParticleConfig(image_size=64, patch_size=8, n_particles=64, n_render=16, anchor_s=0.25,
                       feat_dim=4, bg_feat_dim=4, obj_res_from_fc=4, obj_ch_mult_prior=(1, 2),
                       obj_ch_mult=(1, 2, 2), obj_base_ch=32, obj_final_cnn_ch=32,
                       bg_res_from_fc=8, bg_ch_mult=(1, 1, 2, 2), bg_base_ch=32,
                       bg_final_cnn_ch=32, mlp_hidden_dim=256, enc_layers=1, enc_heads=1)
    w = WorldConfig(horizon=8, context_dim=7, dim=128, ctx_layers=2, ctx_heads=4, dyn_layers=2,
                    dyn_heads=4, dropout=0.1)
    return LpwmConfig(model=ModelConfig(particles=p, world=w),
                      loss=LossConfig(recon="mse", beta_kl=0.08, beta_dyn=0.2, beta_obj=0.08,
                                      kl_balance=0.01),
                      data=DataConfig(batch_size=4), train=TrainConfig(lr=8e-5))


def _dvae_from(base: typing.Callable[[], LpwmConfig], feat_dim: int, base_ch: int,
               ch_mult: tuple[int, ...]) -> LpwmConfig:
    """The LPWM preset `base` with the DVAE's patch grid (`lpwm.baselines.dvae`): f =
    patch_size, M = (H/f)^2 patches of `feat_dim` latents, a CNN of widths base_ch * ch_mult
    (chosen so that the parameter count is close to the LPWM preset's, as the paper's
    baseline)."""
    from lpwm.baselines.dvae import check_dvae_config

    cfg = base()
    p = cfg.model.particles
    cfg.model.kind = "dvae"
    if cfg.model.world.prior_residual:  # the patch prior's residual form is predict_delta
        cfg.model.world.prior_residual, cfg.model.world.predict_delta = False, True
    p.feat_dim, p.bg_base_ch, p.bg_ch_mult = feat_dim, base_ch, tuple(ch_mult)
    p.n_particles = (p.image_size // p.patch_size) ** 2
    check_dvae_config(p)
    return cfg


def _dvae_tiny() -> LpwmConfig:
    """Next to "tiny": 32x32, f = 4 (M = 64 patches, as tiny's proposals), d_p = 16, D = 64,
    Adam at 1e-3 (no transparency warm-up: the DVAE has no particles)."""
    cfg = _dvae_from(_tiny, 16, 32, (1, 2, 2))
    cfg.train.transparency_warmup = 0
    return cfg


def _dvae_small() -> LpwmConfig:
    """Next to "bench-small" (7.0M parameters): 64x64, f = 8 (M = 64 patches), d_p = 32,
    D = 128; 6.6M parameters."""
    return _dvae_from(_bench_small, 32, 64, (1, 2, 2, 4))


BUILTIN_PRESETS: dict[str, typing.Callable[[], LpwmConfig]] = {
    "tiny": _tiny,
    "tiny-dlp": _tiny_dlp,
    "tiny-reference": _tiny_reference,
    "tiny-v1": _tiny_v1,
    "small": _small,
    "small-dlp": _small_dlp,
    "small-reference": _small_reference,
    "bench-small": _bench_small,
    "dvae-tiny": _dvae_tiny,
    "dvae-small": _dvae_small,
}
