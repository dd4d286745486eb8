"""The paper's ablation switches (Appendix "Ablation Analysis"): global latent actions
(WorldConfig.ctx_pool "mean" / "attn"), the latent action size (context_dim) and additive
instead of AdaLN positional embeddings (pos_embed="additive")."""
from __future__ import annotations

import pytest
import torch
from test_conditioning import (  # noqa: F401
    _one_thread,
    _particles,
    perturb,
    random_batch,
    small_model_config,
    train_steps,
)

from lpwm.config import LossConfig
from lpwm.context import ContextModule
from lpwm.dynamics import DynamicsModule
from lpwm.models import build_model
from lpwm.nn.tokens import TokenPool
from lpwm.nn.transformer import KVCache


def _modules(n_views: int = 1, **world):
    cfg = small_model_config(n_views, **world)
    torch.manual_seed(0)
    ctx = perturb(ContextModule(cfg.particles, cfg.world)).eval()
    dyn = perturb(DynamicsModule(cfg.particles, cfg.world)).eval()
    return cfg, ctx, dyn


def test_token_pool():
    x = torch.randn(3, 5, 7, 8)
    assert torch.allclose(TokenPool("mean", 8)(x), x.mean(-2, keepdim=True))
    attn = TokenPool("attn", 8)
    with torch.no_grad():
        attn.query.zero_()  # uniform weights: the attention pool is then the mean
    assert torch.allclose(attn(x), x.mean(-2, keepdim=True), atol=1e-6)
    with pytest.raises(ValueError, match="mode"):
        TokenPool("max", 8)


@torch.no_grad()
@pytest.mark.parametrize("pool", ["mean", "attn"])
@pytest.mark.parametrize("n_views", [1, 2])
def test_global_latent_actions(pool, n_views):
    cfg, ctx, dyn = _modules(n_views, ctx_pool=pool)
    bv = 2 * n_views
    state = _particles(bv, 4)
    out = ctx(state)
    for f in ("post_mu", "post_logvar", "prior_mu", "prior_logvar"):
        assert getattr(out, f).shape == (bv, 4, 1, cfg.world.context_dim), f
    if n_views > 1:  # one latent action for the whole multi-view frame
        assert torch.equal(out.post_mu[0], out.post_mu[1])
    # the dynamics broadcasts a global latent action to every particle (and the background)
    z = out.post_mu[:, 1:]
    d_global = dyn(state[:, :3], z)
    d_tokens = dyn(state[:, :3], z.expand(-1, -1, 17, -1))
    assert torch.allclose(d_global.pos_mu, d_tokens.pos_mu, atol=1e-6)
    assert torch.allclose(d_global.bg_mu, d_tokens.bg_mu, atol=1e-6)


@pytest.mark.parametrize("pool", ["mean", "attn"])
def test_global_latent_actions_train_and_roll_out(pool):
    torch.manual_seed(0)
    model = build_model(small_model_config(ctx_pool=pool, action_dim=2))
    batch = random_batch(2, 4, action_dim=2)
    loss, logs = model.compute_loss(batch, LossConfig())
    loss.backward()
    assert torch.isfinite(loss)
    if pool == "attn":
        assert model.context.posterior_pool.key.weight.grad.abs().sum() > 0
    model.eval()
    roll = model.rollout(batch.images()[:, :, 0], 2, 3, actions=batch.actions)
    assert roll.z_context.shape == (2, 4, 1, 5) and roll.frames.shape == (2, 5, 3, 32, 32)


@torch.no_grad()
@pytest.mark.parametrize("context_dim", [1, 3, 14])
def test_latent_action_size(context_dim):
    torch.manual_seed(0)
    model = build_model(small_model_config(context_dim=context_dim)).eval()
    clip = random_batch(2, 4).images()[:, :, 0]
    out = model(clip)
    assert out.ctx.post_mu.shape == (2, 4, 17, context_dim)
    assert model.dynamics.context_proj.in_features == context_dim
    assert model.rollout(clip, 2, 2).z_context.shape == (2, 3, 17, context_dim)


@torch.no_grad()
def test_additive_position_embeddings():
    cfg, ctx, dyn = _modules(2, pos_embed="additive", action_dim=2)
    for tr, emb in ((ctx.pte, ctx.frame_embeddings), (dyn.transformer, dyn.frame_embeddings)):
        assert not tr.pos_embed_t_embedding.requires_grad
        assert emb.requires_grad and emb.shape[1] == tr.block_size
    # perturb() skipped the frozen AdaLN frame embedding: it stays zero
    assert ctx.pte.pos_embed_t_embedding.abs().sum() == 0
    state, acts = _particles(4, 4), torch.randn(4, 4, 2)
    x, c, _ = ctx.condition(ctx.tokens(state), actions=acts)
    x0, _, _ = ctx.condition(ctx.tokens(state))
    assert torch.allclose(x, x0)  # actions only condition AdaLN; embeddings are in the tokens
    # the KV-cache step matches the full pass (the additive frame index follows the cache)
    full = ctx(state, actions=acts)
    cache = KVCache()
    for t in range(4):
        one = ctx.step(state[:, t:t + 1], cache, actions=acts[:, t:t + 1])
        assert torch.allclose(one.prior_mu[:, 0], full.prior_mu[:, t], atol=1e-5)
    z = full.post_mu[:, 1:]
    dfull = dyn(state[:, :3], z)
    cache = KVCache()
    dyn(state[:, :1], z[:, :1], cache=cache)
    for t in range(1, 3):
        one = dyn.step(state[:, t:t + 1], z[:, t:t + 1], cache)
        assert torch.allclose(one.pos_mu[:, 0], dfull.pos_mu[:, t], atol=1e-5)


def test_additive_position_embeddings_train():
    torch.manual_seed(0)
    model = build_model(small_model_config(pos_embed="additive"))
    losses = train_steps(model, random_batch(2, 4), steps=4)
    assert losses[-1] < losses[0]
    assert model.context.frame_embeddings.grad is not None
    assert model.context.pte.pos_embed_t_embedding.grad is None
