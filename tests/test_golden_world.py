"""Golden tests of the context and dynamics modules against the reference fixtures
(tests/golden/<case>/, described in tests/golden/README.md), plus KV-cache and shape tests.

The fixtures are the repository's tests/golden ($LPWM_REFERENCE_DIR overrides the folder).
"""
from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch

from lpwm.config import ParticleConfig, WorldConfig
from lpwm.context import ContextModule
from lpwm.dynamics import DynamicsModule
from lpwm.nn.tokens import ParticleTokenProjection
from lpwm.nn.transformer import KVCache, SpatioTemporalTransformer
from lpwm.reference.fixtures import reference_case_dir
from lpwm.reference.world_keys import (
    configs_from_model_kwargs,
    is_world_key,
    load_world_weights,
    map_world_key,
)
from lpwm.types import ParticleState

CASES = ["lpwm", "lpwm_action", "lpwm_goal", "lpwm_multiview", "lpwm_language", "lpwm_normrgb",
         "lpwm_resblock", "lpwm_fc_proj"]
ATTRS = ["z_" + f for f in ParticleState.FIELDS]  # the fixtures' names: z_pos, ..., z_bg
DYN_FIELDS = ["pos_mu", "pos_logvar", "scale_mu", "scale_logvar", "depth_mu", "depth_logvar",
              "transp_a", "transp_b", "feat_mu", "feat_logvar", "bg_mu", "bg_logvar"]
TOL = 1e-4


def assert_close(name: str, got: torch.Tensor, want, tol: float = TOL) -> None:
    want = torch.as_tensor(np.asarray(want))
    assert got.shape == want.shape, f"{name}: shape {tuple(got.shape)} != {tuple(want.shape)}"
    diff = (got.detach().double() - want.double()).abs().max().item()
    assert diff <= tol, f"{name}: max |diff| = {diff:.3e} > {tol:.0e}"


class Case:
    """One fixture folder with the world modules built and loaded (eval mode)."""

    def __init__(self, name: str):
        path = reference_case_dir(name)
        torch.manual_seed(0)
        self.name = name
        self.config = json.loads((path / "config.json").read_text())
        keys = json.loads((path / "state_dict_keys.json").read_text())
        with np.load(path / "state_dict.npz") as sd:
            self.state = {k: torch.from_numpy(np.array(sd[e.get("alias_of", k)]))
                          for k, e in keys.items()}
        with np.load(path / "outputs.npz") as f:
            self.out = {k: f[k] for k in f.files}
        with np.load(path / "inputs.npz") as f:
            self.inputs = {k: f[k] for k in f.files}
        with np.load(path / "rollout.npz") as f:
            self.rollout = {k: f[k] for k in f.files}
        self.pcfg, self.wcfg = configs_from_model_kwargs(self.config["model_kwargs"])
        self.ctx = ContextModule(self.pcfg, self.wcfg).eval()
        self.dyn = DynamicsModule(self.pcfg, self.wcfg).eval()
        load_world_weights(self.ctx, self.dyn, self.state)

    def t(self, key: str) -> torch.Tensor:
        return torch.from_numpy(self.out[key])

    def inp(self, key: str):
        return torch.from_numpy(self.inputs[key]) if key in self.inputs else None

    def particles(self, prefix: str) -> ParticleState:
        """The particle state recorded under `prefix` (e.g. "ctx_in/z_pos", ...)."""
        return ParticleState(*(self.t(prefix + a) for a in ATTRS))

    def ctx_inputs(self):
        """(particles of the F frames, conditioning kwargs) exactly as the reference fed them."""
        z = self.particles("ctx_in/")
        kw = {"actions": self.inp("actions"), "lang": self.inp("lang_embed")}
        if self.wcfg.goal_condition:  # the goal frame is the last one (docs/reference.md §11)
            kw["goal_proj"] = self.ctx.project_goal(z[:, -1:])
            z = z[:, :-1]
        return z, kw


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These ops are tiny: extra threads only contend on a shared machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@functools.cache
def load(name: str) -> Case:
    return Case(name)


@pytest.fixture(params=CASES)
def case(request) -> Case:
    return load(request.param)


@torch.no_grad()
def test_weights_and_anchors(case):
    assert_close("ctx particles_anchor", case.ctx.particles_anchor,
                 case.state["ctx_module.particles_anchor"], 0.0)
    assert_close("dyn particles_anchor", case.dyn.particles_anchor,
                 case.state["dyn_module.particles_anchor"], 0.0)


@torch.no_grad()
def test_context_golden(case):
    z, kw = case.ctx_inputs()
    out = case.ctx(z, **kw)
    for field, key in (("post_mu", "post_mu"), ("post_logvar", "post_logvar"),
                       ("post_mu", "z_post"), ("prior_mu", "prior_mu"),
                       ("prior_logvar", "prior_logvar"), ("prior_mu", "z_prior")):
        assert_close(f"{case.name} ctx/{key}", getattr(out, field),
                     case.out["ctx/" + key])
    if case.wcfg.goal_condition:
        assert_close("ctx/goal_proj", out.goal_proj, case.out["ctx/goal_proj"])


@torch.no_grad()
def test_dynamics_golden(case):
    d = case.dyn(case.particles("dyn_in/"), case.t("dyn_in/z_context"))
    for f in DYN_FIELDS:
        assert_close(f"{case.name} dyn/{f}", getattr(d, f), case.out["dyn/" + f])


@torch.no_grad()
def test_policy_rollout_steps(case):
    """Each step of the policy rollout (docs/reference.md §5), teacher-forced from the stored history:
    the latent action from the context window and the next frame's dynamics means."""
    r, horizon = case.rollout, case.wcfg.horizon
    z = ParticleState(*(torch.from_numpy(r["policy/" + a]) for a in ATTRS))
    zc = torch.from_numpy(r["policy/z_context"])
    acts = case.inp("actions_clip")
    kw = {"lang": case.inp("lang_embed")}
    if case.wcfg.goal_condition:
        kw["goal_proj"] = torch.from_numpy(r["policy/goal_proj"])
    first = case.ctx(z[:, :2], actions=None if acts is None else acts[:, :2], **kw)
    assert_close("policy/z_context[:, 0]", first.post_mu[:, 1], zc[:, 0])
    for n in range(1, zc.shape[1]):
        s = max(0, n + 1 - horizon)
        hist = z[:, s:n + 1]
        out = case.ctx(hist, actions=None if acts is None else acts[:, s:n + 1], **kw)
        assert_close(f"policy/z_context[:, {n}]", out.prior_mu[:, -1], zc[:, n])
        d = case.dyn(hist, zc[:, s:n + 1]).last()
        transp = (d.transp_a / (d.transp_a + d.transp_b)).unsqueeze(-1)
        new = d.mean()  # the next frame as `lpwm.rollout` generates it
        for f, v in zip(ParticleState.FIELDS,
                        (d.pos_mu, d.scale_mu, transp, d.depth_mu, d.feat_mu, d.bg_mu), strict=True):
            assert_close(f"policy/z_{f}[:, {n + 1}]", v[:, 0], getattr(z, f)[:, n + 1])
            assert torch.equal(getattr(new, f), v), f


@torch.no_grad()
@pytest.mark.parametrize("name", ["lpwm", "lpwm_multiview", "lpwm_language"])
def test_kv_cache_step_equals_full_pass(name):
    c = load(name)
    z, kw = c.ctx_inputs()
    full = c.ctx(z, **kw)
    cache = KVCache()
    for t in range(z.n_frames):
        acts = None if kw["actions"] is None else kw["actions"][:, t:t + 1]
        one = c.ctx.step(z[:, t:t + 1], cache, actions=acts, lang=kw["lang"],
                         goal_proj=kw.get("goal_proj"))
        assert_close(f"ctx step {t} post_mu", one.post_mu[:, 0], full.post_mu[:, t], 1e-5)
        assert_close(f"ctx step {t} prior_mu", one.prior_mu[:, 0], full.prior_mu[:, t], 1e-5)
    dz, dzc = c.particles("dyn_in/"), c.t("dyn_in/z_context")
    dfull = c.dyn(dz, dzc)
    cache = KVCache()
    c.dyn(dz[:, :2], dzc[:, :2], cache=cache)  # prefill two frames, then step
    for t in range(2, dz.n_frames):
        one = c.dyn.step(dz[:, t:t + 1], dzc[:, t:t + 1], cache)
        for f in DYN_FIELDS:
            assert_close(f"dyn step {t} {f}", getattr(one, f)[:, 0], getattr(dfull, f)[:, t], 1e-5)
    assert cache.length == dz.n_frames


def _perturbed_transformer(**kw) -> SpatioTemporalTransformer:
    torch.manual_seed(1)
    tr = SpatioTemporalTransformer(**kw).eval()
    with torch.no_grad():  # AdaLN-Zero starts as the identity: make the blocks do something
        for p in tr.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return tr


@torch.no_grad()
def test_transformer_step_equals_causal_pass():
    tr = _perturbed_transformer(dim=16, heads=2, layers=2, block_size=5, out_dim=8)
    x, c = torch.randn(3, 5, 4, 16), torch.randn(3, 5, 4, 16)
    full = tr(x, c)
    cache = KVCache()
    steps = torch.cat([tr.step(x[:, t:t + 1], c[:, t:t + 1], cache) for t in range(5)], dim=1)
    assert_close("step vs forward", steps, full, 1e-5)
    assert_close("forward on a prefix", tr(x[:, :3], c[:, :3]), full[:, :3], 1e-5)
    with pytest.raises(ValueError, match="block_size"):
        tr.step(x[:, :1], c[:, :1], cache)
    with pytest.raises(ValueError, match="empty cache"):
        tr(x, c, cache)


def _tiny_configs(n_views: int = 2) -> tuple[ParticleConfig, WorldConfig]:
    p = ParticleConfig(image_size=16, patch_size=8, n_particles=4, n_render=2, feat_dim=3,
                       bg_feat_dim=5, mlp_hidden_dim=8, n_views=n_views)
    w = WorldConfig(horizon=3, context_dim=6, dim=16, ctx_layers=1, ctx_heads=2, dyn_layers=2,
                    dyn_heads=4, action_dim=2, language_dim=7, language_max_len=3,
                    goal_condition=True)
    return p, w


def _particles(bv: int, t: int, m: int, p: ParticleConfig) -> ParticleState:
    return ParticleState(pos=torch.randn(bv, t, m, 2), scale=torch.randn(bv, t, m, 2),
                         transp=torch.rand(bv, t, m, 1), depth=torch.randn(bv, t, m, 1),
                         feat=torch.randn(bv, t, m, p.feat_dim),
                         bg=torch.randn(bv, t, p.bg_feat_dim))


@torch.no_grad()
@pytest.mark.parametrize("n_views", [1, 2])
def test_shapes_all_conditionings(n_views):
    p, w = _tiny_configs(n_views)
    ctx, dyn = ContextModule(p, w).eval(), DynamicsModule(p, w).eval()
    b, m, dc = 2, p.n_particles, w.context_dim
    bv = b * n_views
    z = _particles(bv, w.horizon + 1, m, p)
    goal = ctx.project_goal(z[:, :1])
    assert goal.shape == (bv, 1, m + 1, w.dim)
    out = ctx(z, actions=torch.randn(bv, w.horizon + 1, w.action_dim),
              lang=torch.randn(b, 5, w.language_dim), goal_proj=goal)
    for f in ("post_mu", "post_logvar", "prior_mu", "prior_logvar"):
        assert getattr(out, f).shape == (bv, w.horizon + 1, m + 1, dc), f
    d = dyn(z[:, :w.horizon], out.post_mu[:, 1:])
    shapes = {"pos_mu": 2, "pos_logvar": 2, "scale_mu": 2, "scale_logvar": 2, "depth_mu": 1,
              "depth_logvar": 1, "feat_mu": p.feat_dim, "feat_logvar": p.feat_dim}
    for f, k in shapes.items():
        assert getattr(d, f).shape == (bv, w.horizon, m, k), f
    assert d.transp_a.shape == d.transp_b.shape == (bv, w.horizon, m)
    assert d.bg_mu.shape == d.bg_logvar.shape == (bv, w.horizon, p.bg_feat_dim)
    assert torch.allclose(d.transp_a * d.transp_b, torch.full_like(d.transp_a, 1e-2), rtol=1e-4)


def test_token_projection_encoder_variant_and_masking():
    """The encoder's variant (no depth, with a score input) and the inactive-particle rule."""
    proj = ParticleTokenProjection(4, 4, 8, 6, depth=False, score=True, origin=True)
    assert proj.attributes == ("xy", "scale", "features", "obj_on", "score", "origin")
    assert not hasattr(proj, "depth_mask")
    pos, scale, feat, score = (torch.randn(2, 5, 2), torch.randn(2, 5, 2),
                               torch.randn(2, 5, 4), torch.randn(2, 5, 1))
    origin = torch.randn(5, 2)
    transp = torch.tensor([0.1, 0.2, 0.21, 0.9, 0.0]).view(1, 5, 1).expand(2, 5, 1)
    tok = proj(pos, scale, feat, transp=transp, origin=origin, score=score)
    assert tok.shape == (2, 5, 6)
    # inactive particles (z_t <= 0.2) do not depend on their position, scale or features
    tok2 = proj(pos + 1, scale - 1, feat * 2, transp=transp, origin=origin, score=score)
    inactive = transp[0, :, 0] <= 0.2
    assert torch.equal(tok[:, inactive], tok2[:, inactive])
    assert not torch.isclose(tok[:, ~inactive], tok2[:, ~inactive]).all()
    assert proj.project_bg(torch.randn(3, 4)).shape == (3, 6)


def test_world_key_map():
    assert map_world_key("ctx_module.pte.head.head.weight") == ("ctx", "pte.head.head.weight")
    assert map_world_key("ctx_module.prior_decoder.context_head.1.bias") == \
        ("ctx", "prior_head.bias")
    assert map_world_key("dyn_module.particle_projection.bg_features_projection.3.bias") == \
        ("dyn", "tokens.bg_projection.3.bias")
    assert map_world_key("dyn_module.particle_projection.particle_embedding") == \
        ("dyn", "particle_embedding")
    assert map_world_key("dyn_module.particle_transformer.blocks.0.temp_block.attn.mask") is None
    assert not is_world_key("dyn_module.context_decoder.pte.head.head.weight")
    with pytest.raises(KeyError):
        map_world_key("encoder_module.ctx_enc.pte.head.head.weight")
