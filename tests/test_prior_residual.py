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
