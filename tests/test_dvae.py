"""The DVAE patch baseline (paper Appendix "Baseline Details: DVAE"): construction, presets,
shapes, the objective, training through compute_loss, rollouts and every conditioning."""
from __future__ import annotations

import dataclasses

import pytest
import torch
from test_conditioning import (  # noqa: F401
    _one_thread,
    hash_encoder,
    perturb,
    random_batch,
    small_model_config,
    train_steps,
)

from lpwm.baselines.dvae import DVAEWorldModel, PatchRollout, check_dvae_config
from lpwm.config import ConfigError, LossConfig, ModelConfig
from lpwm.models import build_model
from lpwm.presets import get_preset


def dvae_config(n_views: int = 1, **world) -> ModelConfig:
    """32x32 frames, f = 8: a 4x4 grid of M = 16 patches with 8-d latents."""
    cfg = small_model_config(n_views, **world)
    p = dataclasses.replace(cfg.particles, feat_dim=8, bg_ch_mult=(1, 1, 2, 2))
    return ModelConfig(kind="dvae", particles=p, world=cfg.world)


def test_build_and_presets():
    model = build_model(dvae_config())
    assert isinstance(model, DVAEWorldModel)
    for name, ref in (("dvae-tiny", "tiny"), ("dvae-small", "bench-small")):
        cfg, lp = get_preset(name), get_preset(ref)
        assert cfg.model.kind == "dvae"
        assert cfg.model.particles.n_particles == lp.model.particles.n_particles  # M as LPWM
        assert cfg.model.particles.feat_dim > lp.model.particles.feat_dim  # larger latent
        # the same context / dynamics transformers; a residual prior is predict_delta for patches
        w = lp.model.world
        assert cfg.model.world == dataclasses.replace(
            w, prior_residual=False, predict_delta=w.predict_delta or w.prior_residual)
        assert cfg.train == lp.train or name == "dvae-tiny"  # dvae-tiny: no transparency warm-up
        assert isinstance(build_model(cfg.model), DVAEWorldModel)
    with pytest.raises(ValueError, match="model.kind"):
        build_model(dataclasses.replace(dvae_config(), kind="vqvae"))


def test_config_errors_name_the_option():
    p = dvae_config().particles
    assert check_dvae_config(p) == 4
    with pytest.raises(ConfigError, match="patch_size=6"):
        check_dvae_config(dataclasses.replace(p, patch_size=6))
    with pytest.raises(ConfigError, match="bg_ch_mult"):
        check_dvae_config(dataclasses.replace(p, bg_ch_mult=(1, 2)))
    with pytest.raises(ConfigError, match="n_particles=8"):
        check_dvae_config(dataclasses.replace(p, n_particles=8))
    m = dvae_config()
    m.world.prior_residual = True  # a particle option, refused rather than ignored
    with pytest.raises(ConfigError, match="prior_residual.*predict_delta"):
        m.validate("model")


@torch.no_grad()
def test_shapes_and_rollouts():
    torch.manual_seed(0)
    model = build_model(dvae_config()).eval()
    clip = random_batch(2, 6).images()[:, :, 0]
    out = model(clip[:, :4], deterministic=True)
    assert out.post.mu.shape == (2, 4, 16, 8) and out.rec.shape == (2, 4, 3, 32, 32)
    assert out.ctx.post_mu.shape == (2, 4, 16, 5) and out.dyn.mu.shape == (2, 3, 16, 8)
    assert 0 <= out.rec.min() and out.rec.max() <= 1
    r = model.rollout(clip, 2, 5)
    assert isinstance(r, PatchRollout)
    assert r.frames.shape == (2, 7, 3, 32, 32) and r.z_context.shape == (2, 6, 16, 5)
    la = model.rollout(clip, 2, 4, mode="latent_action")
    assert la.frames.shape == (2, 6, 3, 32, 32)
    # the conditioning frames are the reconstructions of the posterior means
    assert torch.allclose(r.frames[:, :2], model.decode(model.encode(clip[:, :2], True).mu))
    with pytest.raises(ValueError, match="needs 8"):
        model.rollout(clip, 2, 6, mode="latent_action")


def test_trains_through_compute_loss():
    torch.manual_seed(0)
    model = build_model(dvae_config())
    batch = random_batch(2, 4)
    losses = train_steps(model, batch)
    assert losses[-1] < losses[0]
    _, logs = model.compute_loss(batch, LossConfig())
    assert {"loss", "loss_rec", "kl", "kl_dyn", "loss_kl_context", "psnr"} <= set(logs)


@torch.no_grad()
def test_padded_frames_do_not_count():
    torch.manual_seed(0)
    model = perturb(build_model(dvae_config())).eval()
    batch = random_batch(2, 4)
    batch.valid[1, 3] = False
    cfg = LossConfig(use_done_mask=True)
    a, _ = model.compute_loss(batch, cfg, deterministic=True)
    batch.frames[1, 3] = 255 - batch.frames[1, 3]
    b, _ = model.compute_loss(batch, cfg, deterministic=True)
    assert abs(a.item() - b.item()) <= 1e-5 * abs(a.item())
    c, _ = model.compute_loss(batch, LossConfig(use_done_mask=False), deterministic=True)
    assert abs(c.item() - b.item()) > 1e-3


@torch.no_grad()
def test_every_conditioning(hash_encoder):  # noqa: F811
    from lpwm.conditioning import conditioned_rollout
    torch.manual_seed(0)
    cfg = dvae_config(2, action_dim=2, goal_condition=True, language_dim=6, language_max_len=8)
    model = perturb(build_model(cfg)).eval()
    batch = random_batch(2, 4, v=2, action_dim=2, goal=True, instruction=["push red left", "go"])
    loss, _ = model.compute_loss(batch, LossConfig())
    assert torch.isfinite(loss)
    r = conditioned_rollout(model, batch, 2, 3)
    assert r.frames.shape == (4, 5, 3, 32, 32) and r.goal_proj.shape == (4, 1, 16, 32)
    other = {"actions": torch.ones(2, 5, 2), "instruction": "move the blue ball up",
             "goal": batch.goal.flip(2)}
    for k, v in other.items():
        r2 = conditioned_rollout(model, batch, 2, 3, **{k: v})
        assert (r.frames[:, 2:] - r2.frames[:, 2:]).abs().mean() > 1e-5, k
    with pytest.raises(ValueError, match="pass actions"):
        model.compute_loss(random_batch(2, 4, v=2, goal=True, instruction=["a", "b"]), LossConfig())
