"""Rollouts of the world model (paper Sec. 4 "generation"; docs/reference.md §5).

`rollout(model, clip, cond, horizon, mode)` follows the reference's `sample_from_x`: the `cond`
first frames are encoded with means; latent actions inside the conditioning window come from the
inverse head; later ones from the latent policy ("policy") or from the inverse head on the
ground-truth clip ("latent_action"); the context and dynamics see the last <= T frames (the
inverse head on ground truth sees the last <= T+1, the frame it explains included).

Caching (``use_cache=True``, the default). Temporal attention is causal and spatial attention is
per frame, so while a window keeps its first frame (history <= T frames) each step runs only the
new frame through the context and dynamics transformers (`step` with a `KVCache`). Once the
window slides, every frame's index in the window changes, and with it its absolute temporal
embedding, which enters every layer through AdaLN: the cached keys/values are then stale and
the window is recomputed in full, exactly as the reference does (there is no exact re-indexing:
a frame's hidden state at every layer depends on its position). In "latent_action" mode the
ground-truth frames are encoded once; the inverse head's windows that start at frame 0 are all
prefixes of one sequence, so a single causal pass gives all of them, and the sliding windows
(all T+1 frames long) are batched into a few calls. Past the window three things cut the
recomputation without changing what is computed: only the newest frame goes through the last
block's temporal sub-block and the heads (`SpatioTemporalTransformer.forward(last_only=True)`;
the other frames' keys and values are still needed); the context's AdaLN modulations, which
depend only on the embeddings, goal and language, are computed once per window shape
(`ModulationCache`); and each frame's dynamics tokens and the latent-action part of its
modulations are computed once (`_DynamicsFrames`; the temporal embedding's part is added per
window). ``use_cache=False`` runs the plain loop (the reference's order of work) and gives the
same result up to float rounding.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Optional

import torch

from lpwm.nn.tokens import TextTokens, split_text
from lpwm.nn.transformer import KVCache, ModulationCache, Modulations
from lpwm.types import ParticleState
from lpwm.utils import sample_gauss

# the most frames (batch x window length) one batched ground-truth context call may hold
_GT_FRAMES_PER_CALL = 512


@dataclass
class Rollout:
    """A generated clip: `frames` [B, c+h, C, H, W] in [0, 1] (the c conditioning frames
    reconstructed, then h generated); the particle `state` [B, c+h, M, ·] (bg [B, c+h, d_bg]:
    the encoder's means on the conditioning frames, the dynamics' means after them); latent
    actions `z_context` [B, c+h-1, M+1, d_c] (index j: transition j -> j+1); the particles
    rendered in the conditioning frames `cond_render_idx` [B, c, L] and in the generated ones
    `render_idx_generated` [B, h, L]; the goal conditioning used, `goal_proj`."""

    frames: torch.Tensor
    state: ParticleState
    z_context: torch.Tensor
    render_idx_generated: torch.Tensor
    cond_render_idx: torch.Tensor
    goal_proj: Optional[torch.Tensor] = None


def rollout_lengths(T: int, clip: torch.Tensor, cond: int, horizon: int, mode: str,
                    actions: Optional[torch.Tensor]):
    """Check a rollout request and size it: (need, n_total, actions).

    need: the clip frames the rollout reads (cond, or cond + horizon with latent actions from
    the ground truth, mode "latent_action"); n_total = cond + horizon; actions [B, >=n_total, A]
    padded with its last action when shorter (None stays None). ValueError names the argument.
    """
    if mode not in ("policy", "latent_action"):
        raise ValueError(f"mode={mode!r}: expected 'policy' or 'latent_action'")
    if not 1 <= cond <= T + 1:
        raise ValueError(f"cond={cond} must be in [1, T+1={T + 1}]")
    if horizon < 0:
        raise ValueError(f"horizon={horizon} must be >= 0")
    need = cond + horizon if mode == "latent_action" else cond
    if clip.shape[1] < need:
        raise ValueError(f"clip has {clip.shape[1]} frames; mode={mode!r} with cond={cond} and "
                         f"horizon={horizon} needs {need}")
    n_total = cond + horizon
    if actions is not None and actions.shape[1] < n_total:
        actions = torch.cat([actions, actions[:, -1:].expand(-1, n_total - actions.shape[1], -1)], 1)
    return need, n_total, actions


@torch.no_grad()
def rollout(model: torch.nn.Module, clip, cond, horizon, mode, deterministic, actions, lang, goal,
            use_cache: bool = True) -> Rollout:
    """Reference `sample_from_x` semantics (docs/reference.md §5), with each
    ground-truth frame encoded once instead of once per step.

    clip [B, F, C, H, W] (views folded into B, view inner); actions [B, >=cond+horizon, A]
    (padded with its last action when shorter); lang [B, K, E]; goal [B, C, H, W].
    use_cache: KV-cached steps and batched ground-truth context (module docstring); False runs
    the plain per-step recomputation. model: a dynamic `lpwm.world_model.WorldModel` (which
    imports this module for `WorldModel.rollout`).
    """
    need, n_total, actions = rollout_lengths(model.cfg.world.horizon, clip, cond, horizon, mode,
                                             actions)
    goal_proj = model.goal_projection(goal) if goal is not None else None
    enc = model.encode(clip[:, :need], deterministic=True)
    run = _generate_cached if use_cache else _generate_plain
    hist, z_ctx = run(model, enc.state, cond, n_total, mode, deterministic, actions, lang,
                      goal_proj)
    cond_rend = model.decode_selected(hist[:, :cond], enc.render_idx[:, :cond])
    frames = [model.to_rgb(cond_rend.rec)]
    idx = model.generated_render_idx(hist.transp[:, cond:], model.cfg.particles.n_render)
    if horizon > 0:
        gen = model.decode_selected(hist[:, cond:], idx)
        frames.append(model.to_rgb(gen.rec))
    return Rollout(frames=torch.cat(frames, 1), state=hist, z_context=z_ctx,
                   render_idx_generated=idx, cond_render_idx=enc.render_idx[:, :cond],
                   goal_proj=goal_proj)


def _generate_plain(model, gt: ParticleState, cond, n_total, mode, deterministic, actions, lang,
                    goal_proj):
    """The reference's loop: every step reruns the context and dynamics over its whole window.
    gt: the encoded clip [B, need, ...]. Returns (the state [B, n_total, ...], z_context
    [B, n_total-1, M+1, d_c])."""
    T = model.cfg.world.horizon
    hist = gt[:, :cond]

    def ctx_on(states, lo, hi):
        acts = None if actions is None else actions[:, lo:hi]
        return model.context(states[:, lo:hi], actions=acts, lang=lang, goal_proj=goal_proj)

    c0 = ctx_on(hist, 0, cond)
    z_ctx = [sample_gauss(c0.post_mu, c0.post_logvar, deterministic)[:, 1:cond]]  # transitions 0..cond-2
    if mode == "latent_action":
        for n in range(cond - 1, n_total - 1):
            c = ctx_on(gt, max(0, n + 1 - T), n + 2)
            z_ctx.append(sample_gauss(c.post_mu[:, -1:], c.post_logvar[:, -1:], deterministic))
    z_ctx = torch.cat(z_ctx, 1)
    for n in range(cond - 1, n_total - 1):
        lo = max(0, n + 1 - T)
        if mode == "policy":
            c = ctx_on(hist, lo, n + 1)
            z_new = sample_gauss(c.prior_mu[:, -1:], c.prior_logvar[:, -1:], deterministic)
            z_ctx = torch.cat([z_ctx, z_new], 1)
        d = model.dynamics(hist[:, lo:n + 1], z_ctx[:, lo:n + 1]).last()
        hist = ParticleState.cat([hist, d.mean()])
    return hist, z_ctx


def _generate_cached(model, gt: ParticleState, cond, n_total, mode, deterministic, actions, lang,
                     goal_proj):
    """`_generate_plain` with KV-cached steps while the windows grow, and the ground-truth
    context batched (module docstring). Same arguments and returns. The loop only slices and
    writes into preallocated tensors: nothing in it waits for the device."""
    T = model.cfg.world.horizon
    ctx, dyn = model.context, model.dynamics
    hist = gt.map(lambda g: g.new_empty(g.shape[0], n_total, *g.shape[2:]))
    hist[:, :cond] = gt[:, :cond]

    def acts(lo, hi):
        return None if actions is None else actions[:, lo:hi]

    ctx_cache, ctx_lo = KVCache(), 0  # in policy mode: frames [ctx_lo, ctx_lo + length) of hist
    # the context's condition (embeddings, goal, language) is the same in every call of this
    # rollout (with actions the module does not use it), so its AdaLN modulations are reused
    mods = ModulationCache()
    if mode == "latent_action":
        # one causal pass over the ground-truth prefix gives every window that starts at 0
        n_pre = min(T + 1, n_total)
        c0 = ctx(gt[:, :n_pre], actions=acts(0, n_pre), lang=lang, goal_proj=goal_proj,
                 mod_cache=mods)
    else:
        c0 = ctx(hist[:, :cond], actions=acts(0, cond), lang=lang, goal_proj=goal_proj,
                 cache=ctx_cache if cond < T else None, mod_cache=mods)
    mu, lv = c0.post_mu, c0.post_logvar
    z_ctx = mu.new_empty(mu.shape[0], n_total - 1, *mu.shape[2:])
    z_ctx[:, :cond - 1] = sample_gauss(mu[:, :cond], lv[:, :cond], deterministic)[:, 1:cond]
    steps = range(cond - 1, n_total - 1)
    if mode == "latent_action":
        slid = [n for n in steps if n + 1 > T]  # windows [n+1-T, n+2), all T+1 frames long
        s_mu, s_lv = _gt_windows(model, gt, [n + 1 - T for n in slid], actions, lang, goal_proj,
                                 mods)
        for n in steps:  # in order, so the draws match the plain loop's
            if n + 1 > T:
                i = n - slid[0]
                m, v = s_mu[:, i:i + 1], s_lv[:, i:i + 1]
            else:
                m, v = mu[:, n + 1:n + 2], lv[:, n + 1:n + 2]
            z_ctx[:, n:n + 1] = sample_gauss(m, v, deterministic)

    dyn_cache, dyn_lo, dyn_in = KVCache(), 0, _DynamicsFrames(dyn, T)
    for n in steps:
        lo = max(0, n + 1 - T)
        keep = lo == 0 and n + 1 < T  # the next window starts at 0 too: the cache stays valid
        if mode == "policy":
            if n == cond - 1 and lo == 0:  # the conditioning pass is this window
                c = c0
            elif lo == ctx_lo and ctx_cache.length == n - lo:
                c = ctx.step(hist[:, n:n + 1], cache=ctx_cache, actions=acts(n, n + 1),
                             lang=lang, goal_proj=goal_proj, mod_cache=mods)
            else:  # only the newest frame's latent action is read
                ctx_cache, ctx_lo = KVCache(), lo
                c = ctx(hist[:, lo:n + 1], actions=acts(lo, n + 1), lang=lang,
                        goal_proj=goal_proj, cache=ctx_cache if keep else None, last_only=True,
                        mod_cache=mods)
            z_ctx[:, n:n + 1] = sample_gauss(c.prior_mu[:, -1:], c.prior_logvar[:, -1:], deterministic)
        for j in range(lo, n + 1):  # the conditioning frames, then each new one
            if j not in dyn_in.tokens:
                dyn_in.add(j, hist[:, j:j + 1], z_ctx[:, j:j + 1])
        if lo == dyn_lo and dyn_cache.length == n - lo:
            d = dyn_in.run(n, n + 1, dyn_cache, hist[:, n:n + 1])
        else:  # only the prior after the newest frame is read
            dyn_cache, dyn_lo = KVCache(), lo
            d = dyn_in.run(lo, n + 1, dyn_cache if keep else None, hist[:, n:n + 1],
                           last_only=True)
        hist[:, n + 1] = d.mean()[:, 0]
    return hist, z_ctx


class _DynamicsFrames:
    """The dynamics' inputs of each frame of a rollout, computed once: its tokens and the part
    of every AdaLN modulation that comes from its latent action (`SpatioTemporalTransformer.
    frame_modulations`). A window then costs the transformer alone: the temporal embedding's
    part of the modulations, which depends on the position the window gives a frame, is
    added per window (c_proj is linear: equal to c_proj of the summed condition up to float
    rounding). Frames that fell out of the window are dropped."""

    def __init__(self, dyn, window: int):
        self.dyn, self.window = dyn, window
        self.tokens: dict[int, torch.Tensor] = {}
        self.latents: dict[int, torch.Tensor] = {}
        self.mods: dict[int, object] = {}

    def add(self, n: int, state: ParticleState, z_ctx: torch.Tensor) -> None:
        """Frame n: its state [B*V, 1, ...] and latent action [B*V, 1, ·, d_c]."""
        tok = self.dyn.particle_tokens(state)
        self.tokens[n], self.latents[n] = tok, z_ctx
        self.mods[n] = self.dyn.transformer.frame_modulations(self.dyn.condition(tok, z_ctx)[1])
        for old in [k for k in self.tokens if k <= n - self.window]:
            del self.tokens[old], self.latents[old], self.mods[old]

    def run(self, lo: int, hi: int, cache: Optional[KVCache], last: ParticleState,
            last_only: bool = False):
        """The dynamics on frames [lo, hi) (one frame after a filled `cache`): `DynamicsOut`.
        last: the particles of the last frame [B*V, 1, ...] (for ``predict_delta`` and
        ``prior_residual``)."""
        dyn = self.dyn
        start = cache.length if cache is not None else 0
        span = range(lo, hi)
        x = torch.cat([self.tokens[j] for j in span], 1)
        z = torch.cat([self.latents[j] for j in span], 1)
        x = dyn.condition(x, z, start=start)[0]  # views merged, additive frame embeddings
        mods = Modulations.cat([self.mods[j] for j in span])
        mods = mods + dyn.transformer.position_modulations(start, hi - lo)
        h = dyn.backbone_mods(x, mods, cache, last_only=last_only)
        return dyn.decode(h if last_only or hi - lo == 1 else h[:, -1:], last)


def _gt_windows(model, gt: ParticleState, starts, actions, lang, goal_proj,
                mods: Optional[ModulationCache] = None):
    """Inverse-head latent actions of the last frame of the ground-truth windows
    [lo, lo + T + 1) for lo in `starts`, batched (views stay inner in the batch; only the last
    frame is computed past the backbone's last keys and values).

    gt: the encoded clip [B*V, F, ...]; mods: the rollout's `ModulationCache`. Returns (mu,
    logvar), each [B*V, len(starts), M+1, d_c] (empty along dim 1 when there are no windows).
    """
    T = model.cfg.world.horizon
    v = model.cfg.particles.n_views
    length = T + 1
    bv = gt.pos.shape[0]
    per_call = max(1, _GT_FRAMES_PER_CALL // (bv * length))
    mus, lvs = [], []
    for i in range(0, len(starts), per_call):
        los = starts[i:i + per_call]
        w = len(los)
        windows = partial(_windows, starts=los, length=length, n_views=v)
        gp = None
        if goal_proj is not None:
            gp = goal_proj[:, None].expand(-1, w, *goal_proj.shape[1:])
            gp = gp.reshape(bv // v, v, w, *goal_proj.shape[1:]).transpose(1, 2).reshape(-1, *goal_proj.shape[1:])
        emb, msk = split_text(lang)
        lg = None if emb is None else emb[:bv // v].repeat_interleave(w, 0)
        if lg is not None and msk is not None:
            lg = TextTokens(lg, msk[:bv // v].repeat_interleave(w, 0))
        c = model.context(gt.map(windows), actions=None if actions is None else windows(actions),
                          lang=lg, goal_proj=gp, last_only=True, mod_cache=mods)
        mus.append(_last_of_windows(c.post_mu, w, v))
        lvs.append(_last_of_windows(c.post_logvar, w, v))
    if not mus:
        shape = (bv, 0, model.cfg.particles.n_particles + 1, model.cfg.world.context_dim)
        empty = gt.pos.new_empty(shape)
        return empty, empty
    return torch.cat(mus, 1), torch.cat(lvs, 1)


def _windows(t: torch.Tensor, starts, length: int, n_views: int) -> torch.Tensor:
    """The windows [lo, lo + length) of t [B*V, F, ...] for lo in `starts`:
    [B*w*V, length, ...], ordered (scene, window, view)."""
    s = torch.stack([t[:, lo:lo + length] for lo in starts], 1)  # [B*V, w, length, ...]
    s = s.view(s.shape[0] // n_views, n_views, *s.shape[1:]).transpose(1, 2)
    return s.reshape(-1, *s.shape[3:])


def _last_of_windows(t: torch.Tensor, w: int, n_views: int) -> torch.Tensor:
    """The last frame of each of w windows (`_windows` order) [B*w*V, length, M+1, d] ->
    [B*V, w, M+1, d]."""
    t = t[:, -1].reshape(t.shape[0] // (w * n_views), w, n_views, *t.shape[2:]).transpose(1, 2)
    return t.reshape(-1, w, *t.shape[3:])
