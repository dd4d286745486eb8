"""Cached rollouts (KV cache while the window grows, batched ground-truth context) equal the
plain per-step recomputation (`rollout(..., use_cache=False)`) within float tolerance."""
import pytest
import torch

from lpwm.models import build_model
from lpwm.presets import get_preset
from lpwm.rollout import rollout
from lpwm.types import ParticleState


def _model(**world):
    cfg = get_preset("tiny-v1").model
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
    for f, a, b in [("frames", plain.frames, cached.frames),
                    ("z_context", plain.z_context, cached.z_context),
                    *zip(plain.state.FIELDS, plain.state.tensors(), cached.state.tensors(), strict=True)]:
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


def _transformer_inputs(b=2, t=5, n=6, d=16, seed=0):
    from lpwm.nn.transformer import SpatioTemporalTransformer
    torch.manual_seed(seed)
    tr = SpatioTemporalTransformer(d, 2, 2, block_size=8, out_dim=3).eval()
    with torch.no_grad():  # AdaLN-Zero starts as the identity: make every block do something
        for name, p in tr.named_parameters():
            if "c_proj" in name:
                p.add_(0.1 * torch.randn_like(p))
    return tr, torch.randn(b, t, n, d), torch.randn(1, 1, n, d)


def test_last_only_equals_the_last_frame_of_the_full_pass():
    from lpwm.nn.transformer import KVCache
    tr, x, c = _transformer_inputs()
    full_cache, last_cache = KVCache(), KVCache()
    with torch.no_grad():
        full = tr(x, c, cache=full_cache)
        last = tr(x, c, cache=last_cache, last_only=True)
    assert last.shape == (2, 1, 6, 3)
    torch.testing.assert_close(last, full[:, -1:], rtol=1e-5, atol=1e-6)
    for a, b in zip(full_cache.keys + full_cache.values, last_cache.keys + last_cache.values, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)  # every frame's keys/values


def test_a_broadcast_condition_equals_the_expanded_one():
    tr, x, c = _transformer_inputs()
    with torch.no_grad():
        torch.testing.assert_close(tr(x, c), tr(x, c.expand(2, 5, 6, 16).clone()),
                                   rtol=1e-5, atol=1e-6)


def test_modulation_cache_reuses_modulations_of_the_same_window():
    from lpwm.nn.transformer import ModulationCache
    tr, x, c = _transformer_inputs()
    mc = ModulationCache()
    with torch.no_grad():
        plain = tr(x, c)
        first = tr(x, c, mod_cache=mc)
        again = tr(x + 1, c, mod_cache=mc)  # new tokens, the same condition and window
        assert len(mc.entries) == 1
        torch.testing.assert_close(first, plain, rtol=0, atol=0)
        torch.testing.assert_close(again, tr(x + 1, c), rtol=0, atol=0)
        tr(x[:, :3], c, mod_cache=mc)  # another length: its own entry
        assert len(mc.entries) == 2


def test_frame_plus_position_modulations_equal_the_modulations():
    from lpwm.nn.transformer import Modulations
    tr, x, _ = _transformer_inputs()
    c = torch.randn(2, 5, 6, 16)  # a condition that differs per frame, as the dynamics'
    with torch.no_grad():
        ref = tr.modulations(c, 2, 5)
        split = tr.frame_modulations(c) + tr.position_modulations(2, 5)
        for a, b in zip(ref.blocks, split.blocks, strict=True):
            for u, v in zip(a, b, strict=True):
                torch.testing.assert_close(v, u, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(split.head, ref.head, rtol=1e-5, atol=1e-6)
        parts = [tr.frame_modulations(c[:, i:i + 1]) for i in range(5)]
        joined = Modulations.cat(parts)
        torch.testing.assert_close(joined.head, tr.frame_modulations(c).head, rtol=1e-5, atol=1e-6)


def test_context_with_actions_does_not_use_the_modulation_cache():
    from lpwm.nn.transformer import ModulationCache
    model = _model(action_dim=3)
    ctx = model.context
    m = ctx.n_particles
    state = ParticleState(torch.rand(2, 3, m, 2), torch.rand(2, 3, m, 2), torch.rand(2, 3, m, 1),
                          torch.rand(2, 3, m, 1), torch.rand(2, 3, m, 4), torch.rand(2, 3, 4))
    mc = ModulationCache()
    with torch.no_grad():
        ctx(state, actions=torch.randn(2, 3, 3), mod_cache=mc)
    assert not mc.entries


@pytest.mark.parametrize("mode", ["policy", "latent_action"])
def test_residual_prior(mode):
    _compare(_model(prior_residual=True), 2, 6, mode, actions=None, lang=None, goal=None)
    _compare(_model(prior_residual=True, predict_delta=True), 4, 3, mode, actions=None, lang=None,
             goal=None)
