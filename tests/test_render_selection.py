"""`model.particles.render_nms` (lpwm.particles.selection.render_selection): an encoded frame's
L rendered particles chosen by the filtering score V with non-maximum suppression."""
import dataclasses

import pytest
import torch

from lpwm.config import ConfigError, ModelConfig, ParticleConfig, WorldConfig
from lpwm.particles.selection import render_selection
from lpwm.world_model import WorldModel


def test_without_a_radius_it_is_the_l_smallest_scores():
    v = torch.randn(3, 10, generator=torch.Generator().manual_seed(0))
    pos = torch.rand(3, 10, 2) * 2 - 1
    assert torch.equal(render_selection(v, pos, 4), torch.topk(v, 4, largest=False).indices)


def test_suppression_skips_neighbours_of_a_chosen_particle_then_fills_with_them():
    # particles 0, 1, 2 sit together (best scores), 3 and 4 apart from them and from each other
    v = torch.tensor([[0.0, 0.1, 0.2, 0.5, 0.6]])
    pos = torch.tensor([[[0.0, 0.0], [0.05, 0.0], [0.0, 0.05], [0.8, 0.8], [-0.8, 0.8]]])
    assert render_selection(v, pos, 3).tolist() == [[0, 1, 2]]  # plain top-3: one cluster
    assert render_selection(v, pos, 3, radius=0.1).tolist() == [[0, 3, 4]]
    # more slots than free particles: the suppressed ones fill them, best score first
    assert render_selection(v, pos, 5, radius=0.1).tolist() == [[0, 3, 4, 1, 2]]
    # a radius that covers everything gives the plain ascending order
    assert render_selection(v, pos, 5, radius=10.0).tolist() == [[0, 1, 2, 3, 4]]


def test_the_choice_is_per_frame_and_carries_no_gradient():
    v = torch.tensor([[0.0, 0.1, 0.2], [0.2, 0.1, 0.0]], requires_grad=True)
    pos = torch.tensor([[[0.0, 0.0], [0.01, 0.0], [0.9, 0.0]]] * 2, requires_grad=True)
    idx = render_selection(v, pos, 2, radius=0.1)
    assert idx.tolist() == [[0, 2], [2, 1]]
    assert not idx.requires_grad and idx.dtype == torch.int64


P = ParticleConfig(image_size=32, patch_size=4, n_particles=64, n_render=8, anchor_s=0.25,
                   obj_ch_mult=(1, 2), obj_ch_mult_prior=(1,), bg_ch_mult=(1, 2, 2),
                   obj_base_ch=8, obj_final_cnn_ch=8, bg_base_ch=8, bg_final_cnn_ch=8,
                   obj_res_from_fc=8, mlp_hidden_dim=32, init="torch")
W = WorldConfig(horizon=2, dim=32, ctx_layers=1, ctx_heads=2, dyn_layers=1, dyn_heads=2)


def test_the_model_renders_particles_apart_with_the_option():
    x = torch.rand(2, 3, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    models = []
    for nms in (0.0, 5.0):  # proposals start at patch centres 4 px apart
        torch.manual_seed(0)
        cfg = ModelConfig(particles=dataclasses.replace(P, render_nms=nms), world=W)
        cfg.validate("model")
        models.append(WorldModel(cfg).eval())
    models[1].load_state_dict(models[0].state_dict())  # the option adds no parameters
    with torch.no_grad():
        plain, spread = (m.encode(x, deterministic=True) for m in models)
    assert torch.equal(plain.state.pos, spread.state.pos)  # the same particles, other renders
    for post, apart in ((plain, False), (spread, True)):
        idx = post.render_idx.flatten(0, 1)
        px = torch.gather(post.state.pos.flatten(0, 1), 1, idx[..., None].expand(-1, -1, 2))
        d = torch.cdist(px, px) * 16 + torch.eye(idx.shape[-1]) * 99  # pixels (32 / 2)
        if apart:  # 8 of 64 particles spread over the frame: none within 5 px of another
            assert (d.amin((1, 2)) > 5.0).all()
    assert not torch.equal(plain.render_idx, spread.render_idx)
    with pytest.raises(ConfigError, match="render_nms=-1"):
        dataclasses.replace(P, render_nms=-1.0).validate("model.particles")


def test_render_by_transparency_renders_the_most_opaque_particles():
    x = torch.rand(2, 3, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    torch.manual_seed(0)
    cfg = ModelConfig(particles=dataclasses.replace(P, render_by="transparency"), world=W)
    cfg.validate("model")
    model = WorldModel(cfg).eval()
    with torch.no_grad():
        post = model.encode(x, deterministic=True)
    z = post.state.transp[..., 0].flatten(0, 1)  # [B*T, M], the means with deterministic=True
    idx = post.render_idx.flatten(0, 1)
    chosen = torch.gather(z, 1, idx)
    rest = z.masked_fill(torch.zeros_like(z, dtype=torch.bool).scatter(1, idx, True), -1.0)
    assert (chosen.amin(1) >= rest.amax(1)).all()  # no unrendered particle is more opaque
    with pytest.raises(ConfigError, match="render_by"):
        dataclasses.replace(P, render_by="opacity").validate("model.particles")
    assert ParticleConfig().render_by == "variance"
