"""Conditioning: language padding mask, actions, goals, multi-view training, rollout helpers
(paper Appendix "Context" conditioning paragraphs; docs/conditioning.md).

Fresh models start as the identity in every AdaLN-Zero block, so a condition has no effect
before training; tests that check an effect perturb all weights first (as the reference
fixtures do). Text uses a small deterministic stand-in encoder; the real MiniLM and T5 loaders
are tested in test_conditioning_text.py.
"""
from __future__ import annotations

import zlib

import numpy as np
import pytest
import torch

from lpwm.conditioning import (
    TextTokens,
    condition_inputs,
    conditioned_rollout,
    fill_text,
    fold_actions,
    fold_goal,
)
from lpwm.conditioning import text as text_mod
from lpwm.conditioning.text import TextEncoder
from lpwm.config import LossConfig, ModelConfig, ParticleConfig, WorldConfig
from lpwm.context import ContextModule
from lpwm.models import build_model
from lpwm.nn.transformer import KVCache
from lpwm.types import Batch, ParticleState
from lpwm.world_model import WorldModel


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ---------------------------------------------------------------------------------------------
# helpers shared with test_ablations.py and test_dvae.py


def small_model_config(n_views: int = 1, **world) -> ModelConfig:
    """A full LPWM at 32x32 (M = 16 particles, L = 8, D = 32): a few ms per step."""
    p = ParticleConfig(image_size=32, patch_size=8, n_particles=16, n_render=8, feat_dim=4,
                       bg_feat_dim=4, obj_ch_mult_prior=(1, 2), obj_ch_mult=(1, 2),
                       obj_base_ch=8, obj_final_cnn_ch=8, bg_ch_mult=(1, 1, 2), bg_base_ch=8,
                       bg_final_cnn_ch=8, mlp_hidden_dim=64, n_views=n_views)
    kw = dict(horizon=3, context_dim=5, dim=32, ctx_layers=1, ctx_heads=2, dyn_layers=1,
              dyn_heads=2)
    kw.update(world)
    return ModelConfig(particles=p, world=WorldConfig(**kw))


def perturb(module: torch.nn.Module, scale: float = 0.1, seed: int = 1) -> torch.nn.Module:
    """Add N(0, scale^2) to every trainable parameter (AdaLN-Zero blocks then do something)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            if p.requires_grad:
                p.add_(scale * torch.randn(p.shape, generator=g))
    return module


def train_steps(model, batch, steps: int = 6, lr: float = 3e-3, loss_cfg=None) -> list[float]:
    """A few Adam steps of compute_loss on one batch; returns the losses."""
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
    losses = []
    for _ in range(steps):
        loss, _ = model.compute_loss(batch, loss_cfg or LossConfig())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def random_batch(b: int, f: int, v: int = 1, size: int = 32, action_dim: int = 0,
                 goal: bool = False, seed: int = 0, **extra) -> Batch:
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (b, f, v, size, size, 3), dtype=torch.uint8, generator=g)
    return Batch(frames=frames,
                 actions=torch.randn(b, f, action_dim, generator=g) if action_dim else None,
                 goal=frames[:, -1].clone() if goal else None,
                 valid=torch.ones(b, f, dtype=torch.bool), **extra)


class HashTextEncoder(TextEncoder):
    """Deterministic stand-in: one token per word, its embedding seeded by the word."""

    name = "hash"

    def __init__(self, dim: int = 6, max_len: int = 8):
        super().__init__(max_len)
        self.dim = dim
        self.calls = 0

    def _embed(self, texts):
        self.calls += 1
        out = []
        for t in texts:
            words = t.split()[:self.max_len] or [""]
            out.append(torch.stack([torch.randn(self.dim, generator=torch.Generator().manual_seed(
                zlib.crc32(w.encode()))) for w in words]))
        return out


@pytest.fixture
def hash_encoder(monkeypatch):
    """The stand-in registered as the "minilm" encoder of language_dim=6, max_len=8 configs."""
    enc = HashTextEncoder(6, 8)
    monkeypatch.setitem(text_mod._ENCODERS, ("minilm", "", 8), enc)
    return enc


# ---------------------------------------------------------------------------------------------
# language padding mask


def _language_context(padding_mask: bool, n_views: int = 1) -> ContextModule:
    cfg = small_model_config(n_views, language_dim=6, language_max_len=8,
                             language_padding_mask=padding_mask)
    torch.manual_seed(0)
    return perturb(ContextModule(cfg.particles, cfg.world)).eval()


def _particles(bv: int, f: int, m: int = 16, seed: int = 0) -> ParticleState:
    g = torch.Generator().manual_seed(seed)
    return ParticleState(pos=torch.randn(bv, f, m, 2, generator=g),
                         scale=torch.randn(bv, f, m, 2, generator=g),
                         transp=torch.rand(bv, f, m, 1, generator=g),
                         depth=torch.randn(bv, f, m, 1, generator=g),
                         feat=torch.randn(bv, f, m, 4, generator=g),
                         bg=torch.randn(bv, f, 4, generator=g))


def _text(k_real=(3, 2), k_pad: int = 0, garbage: float = 5.0, seed: int = 0) -> TextTokens:
    """Two instructions of k_real tokens, padded to max(k_real) + k_pad with garbage."""
    g = torch.Generator().manual_seed(seed)
    k = max(k_real) + k_pad
    embed = garbage * torch.randn(len(k_real), k, 6, generator=torch.Generator().manual_seed(99 + k))
    mask = torch.zeros(len(k_real), k, dtype=torch.bool)
    real = torch.randn(len(k_real), max(k_real), 6, generator=g)
    for i, n in enumerate(k_real):
        embed[i, :n] = real[i, :n]
        mask[i, :n] = True
    return TextTokens(embed, mask)


def _close(a: torch.Tensor, b: torch.Tensor, tol: float = 1e-5) -> bool:
    return (a - b).abs().max().item() <= tol


@torch.no_grad()
@pytest.mark.parametrize("n_views", [1, 2])
def test_padding_tokens_cannot_change_particle_tokens(n_views):
    ctx = _language_context(True, n_views)
    state = _particles(2 * n_views, 4)
    short = ctx(state, lang=_text(k_pad=0))
    for k_pad, garbage in ((3, 5.0), (5, -7.0)):  # more padding, other padding values
        long = ctx(state, lang=_text(k_pad=k_pad, garbage=garbage))
        for f in ("post_mu", "post_logvar", "prior_mu", "prior_logvar"):
            assert _close(getattr(short, f), getattr(long, f)), (f, k_pad)
    # instruction 1 alone, unpadded, gives the same latent actions as inside the padded batch
    t = _text(k_pad=3)
    alone = ctx(state[n_views:], lang=t.embed[1:, :2])
    assert _close(alone.prior_mu, ctx(state, lang=t).prior_mu[n_views:])


@torch.no_grad()
def test_reference_mode_has_no_mask():
    """language_padding_mask=False is the reference (and the lpwm_language golden case): padded
    tokens take part in attention, so the padding changes the latent actions."""
    ctx = _language_context(False)
    state = _particles(2, 4)
    a = ctx(state, lang=_text(k_pad=0)).prior_mu
    b = ctx(state, lang=_text(k_pad=3)).prior_mu
    assert not _close(a, b, 1e-3)


@torch.no_grad()
def test_padding_mask_kv_cache_and_explicit_mask():
    ctx = _language_context(True)
    state, t = _particles(2, 4), _text(k_pad=2)
    full = ctx(state, lang=t.embed, lang_mask=t.mask)  # explicit mask == TextTokens mask
    assert _close(full.prior_mu, ctx(state, lang=t).prior_mu, 0.0)
    cache = KVCache()
    for i in range(4):
        one = ctx.step(state[:, i:i + 1], cache, lang=t)
        assert _close(one.post_mu[:, 0], full.post_mu[:, i])


@torch.no_grad()
def test_language_model_padding_and_instructions(hash_encoder):
    cfg = small_model_config(language_dim=6, language_max_len=8)
    torch.manual_seed(0)
    model = build_model(cfg)
    assert type(model).__name__ == "LanguageWorldModel"
    perturb(model).eval()
    texts = ["push the red cube left", "push blue"]
    batch = random_batch(2, 4, instruction=texts)
    loss_cfg = LossConfig()
    loss_text, _ = model.compute_loss(batch, loss_cfg, deterministic=True)
    # the same embeddings, precomputed and padded with garbage: identical loss
    tok = hash_encoder.encode(texts)
    padded = torch.cat([tok.embed, 9 * torch.ones(2, 3, 6)], 1)
    mask = torch.cat([tok.mask, torch.zeros(2, 3, dtype=torch.bool)], 1)
    b2 = Batch(**{**batch.__dict__, "instruction": None, "text_embed": padded, "text_mask": mask})
    loss_pre, _ = model.compute_loss(b2, loss_cfg, deterministic=True)
    assert abs(loss_text.item() - loss_pre.item()) <= 1e-5 * abs(loss_text.item())
    assert hash_encoder.calls == 1  # instructions are embedded once, then cached
    # a new instruction in a rollout changes it; the same one reproduces it
    clip = batch.images()[:, :, 0]
    r1 = model.rollout(clip, 2, 3, lang="push the red cube left")
    r2 = model.rollout(clip, 2, 3, lang=["push the red cube left"] * 2)
    r3 = model.rollout(clip, 2, 3, lang="move the green ball up")
    assert _close(r1.frames, r2.frames, 0.0)
    assert not _close(r1.z_context, r3.z_context, 1e-4)


def test_language_needs_text():
    cfg = small_model_config(language_dim=6, language_max_len=8, text_encoder="precomputed")
    model = build_model(cfg)
    with pytest.raises(ValueError, match="precomputed"):
        fill_text(random_batch(2, 4, instruction=["a", "b"]), cfg.world)
    with pytest.raises(ValueError, match="neither text_embed nor instruction"):
        model.compute_loss(random_batch(2, 4), LossConfig())
    with pytest.raises(ValueError, match="language_dim=6"):
        fill_text(random_batch(2, 4, text_embed=torch.zeros(2, 3, 5)), cfg.world)


# ---------------------------------------------------------------------------------------------
# actions


def _action_model(seed: int = 0) -> WorldModel:
    torch.manual_seed(seed)
    return perturb(build_model(small_model_config(action_dim=2))).eval()


@torch.no_grad()
def test_actions_change_the_rollout():
    model = _action_model()
    batch = random_batch(2, 4, action_dim=2)
    a = torch.zeros(2, 7, 2)
    b = a.clone()
    b[:, 1:, 0] = 1.0
    r_a = conditioned_rollout(model, batch, 2, 5, actions=a)
    r_a2 = conditioned_rollout(model, batch, 2, 5, actions=a)
    r_b = conditioned_rollout(model, batch, 2, 5, actions=b)
    assert _close(r_a.frames, r_a2.frames, 0.0)
    assert (r_a.frames[:, 2:] - r_b.frames[:, 2:]).abs().mean() > 1e-4
    # the data's own actions are used when none are given; [F, A] actions serve every clip
    own = conditioned_rollout(model, batch, 2, 2)
    direct = model.rollout(batch.images()[:, :, 0], 2, 2, actions=batch.actions)
    assert _close(own.frames, direct.frames, 0.0)
    shared = conditioned_rollout(model, batch, 2, 5, actions=a[0])
    assert _close(shared.frames, r_a.frames, 0.0)


def test_condition_inputs_errors():
    model = _action_model()
    with pytest.raises(ValueError, match="pass actions"):
        condition_inputs(model, random_batch(2, 4))
    with pytest.raises(ValueError, match="action_dim=2"):
        condition_inputs(model, random_batch(2, 4, action_dim=3))
    plain = build_model(small_model_config())
    with pytest.raises(ValueError, match="built without goal"):
        condition_inputs(plain, random_batch(2, 4), goal=np.zeros((32, 32, 3), np.uint8))
    # data that carries a conditioning the model does not use is fine
    inp = condition_inputs(plain, random_batch(2, 4, action_dim=2, goal=True))
    assert inp.actions is None and inp.goal is None


def test_fold_helpers():
    a = fold_actions(np.ones((5, 2), np.float32), n_views=2, batch_size=3)
    assert a.shape == (6, 5, 2)
    with pytest.raises(ValueError, match=r"\[B, F, A\]"):
        fold_actions(np.ones(5), 1)
    img = np.arange(2 * 8 * 8 * 3, dtype=np.uint8).reshape(2, 8, 8, 3)
    g = fold_goal(img, n_views=2, batch_size=3)
    assert g.shape == (6, 3, 8, 8) and g.dtype == torch.float32
    assert torch.equal(g[1], torch.from_numpy(img[1]).permute(2, 0, 1).float() / 255)
    assert fold_goal(torch.rand(3, 8, 8), 1, 4).shape == (4, 3, 8, 8)
    assert fold_goal(torch.rand(4, 3, 8, 8), 1, 4).shape == (4, 3, 8, 8)
    with pytest.raises(ValueError, match="view"):
        fold_goal(img[0], n_views=2, batch_size=1)


# ---------------------------------------------------------------------------------------------
# goals: goal-conditioned latent policy


def _goal_model(n_views: int = 1) -> WorldModel:
    torch.manual_seed(0)
    return perturb(build_model(small_model_config(n_views, goal_condition=True))).eval()


@torch.no_grad()
def test_goal_conditioned_latent_policy_sampling():
    model = _goal_model()
    batch = random_batch(2, 4, goal=True)
    clip = batch.images()[:, :, 0]
    goal_a = batch.goal_images()[:, 0]
    goal_b = goal_a.flip(-1)
    r = conditioned_rollout(model, batch, 2, 4)
    assert torch.equal(r.goal_proj, model.goal_projection(goal_a))
    assert r.goal_proj.shape == (2, 1, 17, 32)
    # the latent policy is goal-conditioned: another goal, other latent actions and frames
    r_b = model.rollout(clip, 2, 4, goal=goal_b)
    assert not _close(r.z_context[:, 1:], r_b.z_context[:, 1:], 1e-4)
    assert (r.frames[:, 2:] - r_b.frames[:, 2:]).abs().mean() > 1e-5
    # sampling: seeded samples repeat, other seeds differ, the mean path is the deterministic one
    torch.manual_seed(3)
    s1 = model.rollout(clip, 2, 4, deterministic=False, goal=goal_a)
    torch.manual_seed(3)
    s2 = model.rollout(clip, 2, 4, deterministic=False, goal=goal_a)
    torch.manual_seed(4)
    s3 = model.rollout(clip, 2, 4, deterministic=False, goal=goal_a)
    assert _close(s1.frames, s2.frames, 0.0)
    assert not _close(s1.z_context[:, 1:], s3.z_context[:, 1:], 1e-3)
    assert not _close(s1.z_context[:, 1:], r.z_context[:, 1:], 1e-3)
    # the policy prior at the last conditioning frame equals a direct context call
    g = model.encode(clip[:, :2], deterministic=True)
    c = model.context(g.state, goal_proj=model.goal_projection(goal_a))
    assert _close(r.z_context[:, 1], c.prior_mu[:, 1])


@torch.no_grad()
def test_goal_image_given_by_the_user():
    model = _goal_model(n_views=2)
    batch = random_batch(2, 4, v=2, goal=True)
    own = conditioned_rollout(model, batch, 2, 2)
    same = conditioned_rollout(model, batch, 2, 2, goal=batch.goal.numpy())
    other = conditioned_rollout(model, batch, 2, 2, goal=batch.goal[0].flip(1).numpy())
    assert _close(own.frames, same.frames, 0.0)
    assert own.frames.shape == (4, 4, 3, 32, 32)
    assert not _close(own.z_context[:, 1:], other.z_context[:, 1:], 1e-4)


# ---------------------------------------------------------------------------------------------
# multi-view training


def test_multiview_trains_through_compute_loss():
    torch.manual_seed(0)
    cfg = small_model_config(2, action_dim=2, goal_condition=True)
    model = build_model(cfg)
    batch = random_batch(2, 4, v=2, action_dim=2, goal=True)
    losses = train_steps(model, batch)
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]
    # after a few steps the AdaLN-Zero projections are non-zero: every conditioning path learns
    params = dict(model.named_parameters())
    for name in ("context.view_embeddings", "dynamics.view_embeddings",
                 "context.action_proj.0.weight", "context.goal_proj.0.weight"):
        assert params[name].grad is not None and params[name].grad.abs().sum() > 0, name
    _, logs = model.compute_loss(batch, LossConfig())
    assert {"loss_kl_context", "kl_dyn", "psnr"} <= set(logs)
