"""`ParticleConfig.glimpse_decode_scale`: glimpses decoded at k x S pixels a side and placed on
the particle's S-px window (an lpwm option; 1 is the reference's decoder)."""
import dataclasses

import pytest
import torch

from lpwm.config import ConfigError, LossConfig, ModelConfig, ParticleConfig, WorldConfig
from lpwm.objective import elbo
from lpwm.particles.decoder import render_boxes
from lpwm.world_model import WorldModel

P = ParticleConfig(image_size=32, patch_size=8, n_particles=16, n_render=4, anchor_s=0.25,
                   obj_ch_mult=(1, 2), obj_ch_mult_prior=(1, 2), bg_ch_mult=(1, 1, 2),
                   obj_base_ch=8, obj_final_cnn_ch=8, bg_base_ch=8, bg_final_cnn_ch=8,
                   obj_res_from_fc=8, mlp_hidden_dim=32)
W = WorldConfig(horizon=2, dim=32, ctx_layers=1, ctx_heads=2, dyn_layers=1, dyn_heads=2)


@pytest.mark.parametrize("upsample", ["conv", "shuffle"])
def test_glimpses_are_decoded_at_the_scaled_side_and_the_loss_reaches_the_decoder(upsample):
    cfg = dataclasses.replace(P, glimpse_decode_scale=2, glimpse_upsample=upsample)
    cfg.validate("model.particles")
    assert cfg.glimpse_size == 8 and cfg.glimpse_decode_size == 16
    torch.manual_seed(0)
    m = WorldModel(ModelConfig(particles=cfg, world=W))
    x = torch.rand(2, 3, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    out = m(x)
    assert out.render.glimpses.shape[-3:] == (4, 16, 16)
    assert out.rec.shape == x.shape
    # the four sub-pixels of a pixel are free to differ: the glimpse has 16 x 16 values
    gl = out.render.glimpses
    assert not torch.allclose(gl[..., ::2, ::2], gl[..., 1::2, ::2])
    loss, _ = elbo(out, x, cfg, LossConfig(use_done_mask=False))
    loss.backward()
    ref = WorldModel(ModelConfig(particles=P, world=W))
    names = dict(m.named_parameters())
    if upsample == "conv":
        # the extra upsampling level (obj_ch_mult's second width) is trained; the reference's
        # decoder (scale 1) has no such level at this size
        grads = [p.grad for n, p in names.items() if n.startswith("decoder.particle_dec.cnn.up.1")]
        assert not any(n.startswith("decoder.particle_dec.cnn.up.1") for n, _ in ref.named_parameters())
    else:
        # the reference's CNN, with k * k = 4 times the output channels of its last convolution
        shapes = {n: p.shape for n, p in ref.named_parameters()}
        grown = {n for n, p in names.items() if p.shape != shapes.get(n)}
        assert set(names) == set(shapes) and grown and all(
            names[n].shape[0] == 4 * shapes[n][0] for n in grown)
        grads = [names[n].grad for n in grown]
    assert grads and all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads)


@pytest.mark.parametrize("fields, needs", [
    (dict(glimpse_decode_scale=3), r"glimpse_decode_scale=3 must be 1, 2 or 4"),
    (dict(glimpse_upsample="pixel"), r"glimpse_upsample"),
    (dict(glimpse_decode_scale=4), r"obj_ch_mult=\[1, 2\] has 2 levels; decoding 32-px glimpses "
                                   r"\(glimpse_decode_scale=4\) from obj_res_from_fc=8 needs at "
                                   r"least 3"),
])
def test_bad_decode_scales_are_named(fields, needs):
    with pytest.raises(ConfigError, match=needs):
        dataclasses.replace(P, **fields).validate("model.particles")


def test_a_finer_glimpse_covers_the_same_window_with_sharper_edges():
    """A uniform opaque glimpse at S and at 2S px, placed at the same sub-pixel position and
    scale: the same pixels are fully covered, the 2S glimpse covers no pixel outside the S
    glimpse's support, and its soft border is no wider."""
    pos = torch.tensor([[[0.13, -0.21]]])  # [N, L, 2], off the pixel grid
    scale = torch.logit(torch.tensor([[[8.6 / 32, 8.6 / 32]]]))
    transp, depth = torch.ones(1, 1, 1), torch.zeros(1, 1, 1)
    bg = torch.zeros(1, 3, 32, 32)
    masks = {}
    for s in (8, 16):
        gl = torch.ones(1, 1, 4, s, s)
        masks[s] = render_boxes(gl, pos, scale, transp, depth, bg)[1][0, 0, 0]
    full = masks[8] > 1 - 1e-4
    assert full.sum() > 20 and (masks[16][full] > 1 - 1e-4).all()
    assert ((masks[16] > 1e-6) <= (masks[8] > 1e-6)).all()
    soft = {s: int(((m > 1e-6) & (m < 1 - 1e-4)).sum()) for s, m in masks.items()}
    assert soft[16] <= soft[8]


def test_an_obj_ch_mult_with_fewer_levels_decodes_a_coarser_glimpse_as_the_reference():
    """The reference's glimpse decoder takes obj_ch_mult[:n_up + 1]: with fewer levels than
    S / obj_res_from_fc needs, it decodes a coarser glimpse and places it on the S-px window."""
    cfg = dataclasses.replace(P, anchor_s=0.5, obj_res_from_fc=4)  # S = 16, one level short
    cfg.validate("model.particles")
    assert cfg.glimpse_size == 16 and cfg.glimpse_cnn_side == 8 and cfg.glimpse_decode_size == 8
    shuffled = dataclasses.replace(cfg, glimpse_decode_scale=2, glimpse_upsample="shuffle")
    assert shuffled.glimpse_decode_size == 16
    torch.manual_seed(0)
    m = WorldModel(ModelConfig(particles=cfg, world=W)).eval()
    x = torch.rand(1, 3, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        out = m(x, deterministic=True)
    assert out.render.glimpses.shape[-3:] == (4, 8, 8)
    # the coarse glimpse covers the particles' 16-px windows: the masks reach beyond 8 px
    wide = (out.render.alpha_masks[0, 0, :, 0] > 1e-3).any(-2).sum(-1)
    assert int(wide.max()) > 8 and torch.isfinite(out.rec).all()
