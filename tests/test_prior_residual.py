"""`model.world.prior_residual`: the dynamics predicts each attribute as the previous frame's
plus a change, and the untrained prior predicts no change."""
import torch

from lpwm.config import ParticleConfig, WorldConfig
from lpwm.dynamics import DynamicsModule
from lpwm.types import ParticleState


def _state(b=2, t=3, m=16, feat=4, bg=6):
    g = torch.Generator().manual_seed(0)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return ParticleState(pos=0.8 * torch.tanh(r(b, t, m, 2)), scale=r(b, t, m, 2),
                         transp=torch.rand(b, t, m, 1, generator=g), depth=r(b, t, m, 1),
                         feat=r(b, t, m, feat), bg=r(b, t, bg))


def _dyn(residual: bool) -> DynamicsModule:
    p = ParticleConfig(image_size=32, patch_size=8, n_particles=16, n_render=4, feat_dim=4,
                       bg_feat_dim=6)
    w = WorldConfig(horizon=3, dim=32, dyn_layers=1, dyn_heads=2, prior_residual=residual)
    torch.manual_seed(0)
    return DynamicsModule(p, w).eval()


def test_untrained_residual_prior_predicts_no_change():
    s = _state()
    out = _dyn(True)(s, torch.randn(2, 3, 17, 7))
    mean = out.mean()
    for f in ("pos", "scale", "depth", "feat", "bg"):
        torch.testing.assert_close(getattr(mean, f), getattr(s, f), msg=f)
    absolute = _dyn(False)(s, torch.randn(2, 3, 17, 7))  # the same seed: the same transparency
    torch.testing.assert_close(out.transp_a, absolute.transp_a)


def test_untrained_absolute_prior_predicts_the_patch_origins():
    d = _dyn(False)
    out = d(_state(), torch.randn(2, 3, 17, 7))
    torch.testing.assert_close(out.pos_mu, d.particles_anchor.expand_as(out.pos_mu))


def test_residual_prior_changes_follow_the_heads():
    d = _dyn(True)
    with torch.no_grad():
        d.heads.features_head[-1].bias[:4].fill_(0.5)
    s = _state()
    out = d(s, torch.randn(2, 3, 17, 7))
    torch.testing.assert_close(out.feat_mu, s.feat + 0.5)


# ------------------------------------------------------------------ world.prior_base
def _world(base: str):
    from lpwm.config import ModelConfig
    from lpwm.world_model import WorldModel

    p = ParticleConfig(image_size=32, patch_size=8, n_particles=16, n_render=4, feat_dim=4,
                       bg_feat_dim=6, obj_ch_mult=(1, 2), obj_ch_mult_prior=(1, 2),
                       bg_ch_mult=(1, 1, 2), obj_base_ch=8, obj_final_cnn_ch=8, bg_base_ch=8,
                       bg_final_cnn_ch=8, obj_res_from_fc=4, mlp_hidden_dim=32)
    w = WorldConfig(horizon=3, dim=32, ctx_layers=1, ctx_heads=2, dyn_layers=1, dyn_heads=2,
                    prior_residual=True, prior_base=base)
    torch.manual_seed(0)
    return WorldModel(ModelConfig(particles=p, world=w)).train()


def _clip():
    return torch.rand(2, 4, 3, 32, 32, generator=torch.Generator().manual_seed(3))


def test_prior_base_mean_adds_the_change_to_the_previous_posterior_mean():
    # untrained residual heads predict no change: the prior mean is its base
    for base, field in (("mean", "{}_mu"), ("sample", "z_{}")):
        torch.manual_seed(5)
        out = _world(base)(_clip())
        post = out.post
        assert not torch.equal(post.bg_mu, post.z_bg)  # a sampled posterior
        for name, prior in (("bg", out.dyn.bg_mu), ("feat", out.dyn.feat_mu),
                            ("depth", out.dyn.depth_mu), ("scale", out.dyn.scale_mu),
                            ("pos", out.dyn.pos_mu)):
            torch.testing.assert_close(prior, getattr(post, field.format(name))[:, :-1],
                                       msg=f"{base}: {name}")


def test_prior_base_mean_keeps_the_dynamics_inputs_and_the_deterministic_forward():
    x = _clip()
    a, b = _world("mean"), _world("sample")
    with torch.no_grad():
        da, db = a(x, deterministic=True), b(x, deterministic=True)  # means are the samples
    torch.testing.assert_close(da.dyn.bg_mu, db.dyn.bg_mu)
    torch.testing.assert_close(da.dyn.pos_logvar, db.dyn.pos_logvar)


def test_prior_base_is_checked():
    import pytest

    from lpwm.config import ConfigError
    with pytest.raises(ConfigError, match="prior_base"):
        WorldConfig(prior_base="posterior").validate("model.world")
