"""Cached rollouts (KV cache while the window grows, batched ground-truth context) equal the
plain per-step recomputation (`rollout(..., use_cache=False)`) within float tolerance."""
import pytest
import torch

from lpwm.models import build_model
from lpwm.presets import get_preset
from lpwm.rollout import rollout

FIELDS = ("frames", "z_pos", "z_scale", "z_transp", "z_depth", "z_feat", "z_bg", "z_context")


def _model(**world):
    cfg = get_preset("tiny").model
    cfg.particles.image_size = 32
    cfg.particles.patch_size = 8
    cfg.particles.n_particles = 16
    cfg.particles.n_render = 4
    cfg.particles.mlp_hidden_dim = 32
    cfg.world.horizon = 3
    for k, v in world.items():
        setattr(cfg.world if hasattr(cfg.world, k) else cfg.particles, k, v)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    with torch.no_grad():  # AdaLN-Zero starts as the identity: make every block do something
        for name, p in model.named_parameters():
            if "c_proj" in name or "head" in name:
                p.add_(0.05 * torch.randn_like(p))
    return model


def _compare(model, cond, horizon, mode, deterministic=True, **kw):
    views = model.cfg.particles.n_views
    torch.manual_seed(1)
    clip = torch.rand(2 * views, cond + horizon, 3, 32, 32)
    if mode == "policy":
        clip = clip[:, :cond]
    torch.manual_seed(2)
    plain = rollout(model, clip, cond, horizon, mode, deterministic, use_cache=False, **kw)
    torch.manual_seed(2)
    cached = rollout(model, clip, cond, horizon, mode, deterministic, use_cache=True, **kw)
    for f in FIELDS:
        a, b = getattr(plain, f), getattr(cached, f)
        assert a.shape == b.shape, f
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5, msg=f"{mode} cond={cond}: {f}")
    assert torch.equal(plain.render_idx_generated, cached.render_idx_generated)
    assert torch.equal(plain.cond_render_idx, cached.cond_render_idx)


@pytest.mark.parametrize("mode", ["policy", "latent_action"])
@pytest.mark.parametrize("cond", [1, 2, 3, 4])  # T = 3: growing, full and already-sliding windows
def test_cached_equals_plain(mode, cond):
    _compare(_model(), cond, 7, mode, actions=None, lang=None, goal=None)


@pytest.mark.parametrize("mode", ["policy", "latent_action"])
def test_stochastic_draws_match(mode):
    _compare(_model(), 2, 6, mode, deterministic=False, actions=None, lang=None, goal=None)


def test_zero_horizon():
    _compare(_model(), 2, 0, "latent_action", actions=None, lang=None, goal=None)
    _compare(_model(), 2, 0, "policy", actions=None, lang=None, goal=None)


@pytest.mark.parametrize("mode", ["policy", "latent_action"])
def test_conditioning_variants(mode):
    model = _model(action_dim=3)
    _compare(model, 2, 6, mode, actions=torch.randn(2, 5, 3), lang=None, goal=None)  # padded
    model = _model(language_dim=8, language_max_len=4)
    _compare(model, 1, 6, mode, actions=None, lang=torch.randn(2, 5, 8), goal=None)
    model = _model(goal_condition=True)
    _compare(model, 2, 6, mode, actions=None, lang=None, goal=torch.rand(2, 3, 32, 32))


@pytest.mark.parametrize("mode", ["policy", "latent_action"])
def test_multiview(mode):
    _compare(_model(n_views=2), 2, 6, mode, actions=None, lang=None, goal=None)


def test_many_ground_truth_windows_are_chunked(monkeypatch):
    import lpwm.rollout as r
    monkeypatch.setattr(r, "_GT_FRAMES_PER_CALL", 8)  # one window (2 clips x 4 frames) per call
    _compare(_model(), 1, 9, "latent_action", actions=None, lang=None, goal=None)


def test_errors():
    model = _model()
    with pytest.raises(ValueError, match="cond=5"):
        rollout(model, torch.rand(1, 5, 3, 32, 32), 5, 2, "policy", True, None, None, None)
    with pytest.raises(ValueError, match="needs 6"):
        rollout(model, torch.rand(1, 3, 3, 32, 32), 2, 4, "latent_action", True, None, None, None)
