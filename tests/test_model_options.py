"""The reference's model options that the paper's configs leave at their defaults: residual CNN
blocks and middle blocks, the latent <-> feature-map projections ("fc vs fcn") and
normalize_rgb. Each is checked against an independent computation here; the golden cases
lpwm_resblock, lpwm_fc_proj and lpwm_normrgb check them against the reference."""
import dataclasses

import pytest
import torch
import torch.nn.functional as F

from lpwm.config import LossConfig, ModelConfig, ParticleConfig, WorldConfig
from lpwm.nn.cnn import CNNDecoder, CNNEncoder
from lpwm.objective import elbo
from lpwm.reference.convert import convert_key
from lpwm.world_model import WorldModel

P = ParticleConfig(image_size=32, patch_size=8, n_particles=16, n_render=8, anchor_s=0.25,
                   obj_ch_mult=(1, 2), obj_ch_mult_prior=(1, 2), bg_ch_mult=(1, 1, 2),
                   obj_base_ch=8, obj_final_cnn_ch=8, bg_base_ch=8, bg_final_cnn_ch=8,
                   obj_res_from_fc=4, mlp_hidden_dim=64)
W = WorldConfig(horizon=2, dim=32, ctx_layers=1, ctx_heads=2, dyn_layers=1, dyn_heads=2)


def _model(**particles) -> WorldModel:
    torch.manual_seed(0)
    return WorldModel(ModelConfig(particles=dataclasses.replace(P, **particles), world=W)).eval()


def _frames(b=2, f=3):
    g = torch.Generator().manual_seed(1)
    return torch.rand(b, f, 3, 32, 32, generator=g) * 0.8 + 0.1


# ------------------------------------------------------------------ residual and middle blocks
def test_plain_cnn_has_the_paper_structure():
    enc = CNNEncoder(3, 8, (1, 2), 4)
    names = set(enc.state_dict())
    assert "down.0.block.0.conv.weight" in names
    assert not any(n.startswith(("mid.", "norm_out.")) or "nin_shortcut" in n for n in names)


def test_residual_encoder_equals_its_formula():
    torch.manual_seed(0)
    enc = CNNEncoder(3, 8, (1, 2), 4, num_res_blocks=2, residual=True, mid_blocks=True).eval()
    for p in enc.parameters():  # move GroupNorm off its identity init
        p.data.add_(0.1 * torch.randn_like(p))
    x = torch.rand(2, 3, 8, 8)

    def gn(t, m):
        return F.group_norm(t, 4, m.weight, m.bias, 1e-5)

    def res(t, b):
        h = F.conv2d(F.gelu(gn(t, b.norm1)), b.conv1.weight, b.conv1.bias, padding=1)
        h = F.conv2d(F.gelu(gn(h, b.norm2)), b.conv2.weight, b.conv2.bias, padding=1)
        skip = t if b.nin_shortcut is None else F.conv2d(t, b.nin_shortcut.weight, b.nin_shortcut.bias)
        return skip + h

    h = F.conv2d(x, enc.conv_in.weight, enc.conv_in.bias, padding=1)
    for i, level in enumerate(enc.down):
        for b in level.block:
            h = res(h, b)
        if i == 0:
            d = level.downsample.conv
            h = F.conv2d(F.pad(h, (0, 1, 0, 1)), d.weight, d.bias, stride=2)
    h = res(res(h, enc.mid.block_1), enc.mid.block_2)
    h = F.conv2d(F.gelu(gn(h, enc.norm_out)), enc.conv_out.weight, enc.conv_out.bias, padding=1)
    assert torch.allclose(enc(x), h, atol=1e-6)
    assert enc.down[1].block[0].nin_shortcut is not None  # 8 -> 16 channels


def test_residual_decoder_block_counts_and_middle():
    dec = CNNDecoder(4, 8, (1, 2), 3, num_res_blocks=2, residual=True, mid_blocks=True)
    assert [len(level.block) for level in dec.up] == [3, 3]
    assert dec(torch.rand(1, 4, 4, 4)).shape == (1, 3, 8, 8)
    names = set(dec.state_dict())
    assert {"mid.block_1.conv1.weight", "mid.block_2.norm2.bias", "norm_out.weight"} <= names


# ------------------------------------------------------------------ latent <-> feature map
def test_reference_projection_uses_conv_and_reshape_when_the_latent_fills_the_map():
    # feat_dim 16 = 4x4 glimpse cells = obj_res_from_fc^2; bg_feat_dim 64 = 8x8 bg cells
    m = _model(feat_dim=16, bg_feat_dim=64, latent_projection="reference")
    app, bg = m.encoder.particle_features_enc, m.encoder.bg_encoder
    assert app.to_mu is None and app.to_latent.weight.shape == (1, 8, 1, 1)
    assert bg.to_mu is None and bg.to_latent.weight.shape == (1, 8, 1, 1)
    dec = m.decoder.particle_dec
    assert dec.from_latent_lin is None and m.decoder.bg_dec.latent_to_feat_map.from_latent_lin is None
    # the decoder's input map is the latent itself, reshaped to [1, 4, 4]
    z = torch.randn(3, 16)
    out = dec.cnn(z.reshape(3, 1, 4, 4))
    want = torch.cat([torch.sigmoid(out[:, :1]), torch.sigmoid(out[:, 1:])], 1)
    assert torch.allclose(dec(z), want, atol=1e-6)
    # the appearance latent is the flattened 1x1 conv of the glimpse CNN's map
    f = torch.randn(5, 8, 4, 4)
    from lpwm.particles.encoder import map_to_latent
    assert torch.allclose(map_to_latent(app, f),
                          F.conv2d(f, app.to_latent.weight, app.to_latent.bias).flatten(1))
    # the reference's parameter names of these branches load into them
    sd = m.state_dict()
    for ref_key in ("encoder_module.particle_enc.particle_features_enc.to_latent.weight",
                    "encoder_module.bg_encoder.to_latent.bias"):
        assert convert_key(ref_key) in sd


def test_mlp_projection_keeps_the_mlps():
    m = _model(feat_dim=16, bg_feat_dim=64)  # latent_projection="mlp", the default
    sd = m.state_dict()
    for key in ("encoder.particle_features_enc.to_mu.0.weight", "encoder.bg_encoder.to_mu.2.bias",
                "decoder.particle_dec.from_latent_lin.0.weight",
                "decoder.bg_dec.latent_to_feat_map.from_latent_lin.2.weight"):
        assert key in sd


def test_background_map_latent_is_a_coarse_spatial_map_whatever_the_projection():
    # bg_ch_mult (1, 1, 2) on 32x32: the background encoder's map is 8x8; 3 channels per cell
    m = _model(bg_latent="map", bg_feat_dim=192, bg_res_from_fc=8)
    bg, dec = m.encoder.bg_encoder, m.decoder.bg_dec.latent_to_feat_map
    assert bg.to_mu is None and bg.to_latent.weight.shape == (3, 8, 1, 1)
    assert dec.from_latent_lin is None and dec.channels == 3
    # the glimpse latents keep the MLPs of latent_projection="mlp"
    assert m.encoder.particle_features_enc.to_latent is None
    z = torch.randn(2, 192)
    assert torch.equal(dec(z), z.reshape(2, 3, 8, 8))  # cell (i, j) of channel c: z[c*64 + 8i + j]
    img = m.decoder.bg_dec(z)
    assert img.shape == (2, 3, 32, 32)
    # a change of one cell's latent changes the background near that cell more than far away
    z2 = z.clone()
    z2[:, 0] += 5.0  # channel 0, cell (0, 0): the top-left 4x4 pixels
    diff = (m.decoder.bg_dec(z2) - img).abs().mean((0, 1))
    assert diff[:8, :8].mean() > 2 * diff[16:, 16:].mean()  # (GroupNorm spreads a little)
    x = _frames()
    enc = m.encode(x, deterministic=True)
    assert enc.state.bg.shape[-1] == 192


@pytest.mark.parametrize("fields, needs", [({"bg_feat_dim": 100, "bg_res_from_fc": 8}, "multiple of 64"),
                                           ({"bg_feat_dim": 192, "bg_res_from_fc": 4}, "equal to")])
def test_background_map_latent_refuses_sizes_that_do_not_fill_the_map(fields, needs):
    from lpwm.config import ConfigError

    cfg = dataclasses.replace(P, bg_latent="map", **fields)
    with pytest.raises(ConfigError, match=needs) as e:
        cfg.validate("model.particles")
    assert "model.particles.bg_latent='map'" in str(e.value)


@pytest.mark.parametrize("image_size, bg_ch_mult, obj_ch_mult", [(32, (1, 1, 2), (1, 2)),
                                                                   (64, (1, 2, 2, 2), (1, 2, 2))])
def test_map_side_properties_are_the_cnns_output_sides(image_size, bg_ch_mult, obj_ch_mult):
    cfg = dataclasses.replace(P, image_size=image_size, bg_ch_mult=bg_ch_mult,
                              obj_ch_mult=obj_ch_mult, obj_ch_mult_prior=obj_ch_mult)
    bg = CNNEncoder(3, 8, cfg.bg_ch_mult, 8)(torch.zeros(1, 3, image_size, image_size))
    s = cfg.glimpse_size
    glimpse = CNNEncoder(3, 8, cfg.obj_ch_mult, 8)(torch.zeros(1, 3, s, s))
    assert bg.shape[-2:] == (cfg.bg_map_side, cfg.bg_map_side)
    assert glimpse.shape[-2:] == (cfg.glimpse_map_side, cfg.glimpse_map_side)


def test_image_context_token_falls_back_to_an_mlp():
    att = _model(mlp_hidden_dim=40).encoder.particle_inter_enc  # 40 is not a multiple of 8x8
    assert att.to_latent is None and att.to_latent_lin[0].weight.shape == (40, 8 * 64)
    assert convert_key("encoder_module.particle_inter_enc.to_latent_lin.2.weight") in \
        _model(mlp_hidden_dim=40).state_dict()
    assert _model().encoder.particle_inter_enc.to_latent_lin is None  # 64 = 8x8: the 1x1 conv


# ------------------------------------------------------------------ normalize_rgb
def test_normalize_rgb_encodes_in_minus_one_one():
    m = _model(normalize_rgb=True)
    x = _frames()
    enc = m.encode(x, deterministic=True)
    direct = m.encoder((2 * x - 1).flatten(0, 1), True, n_frames=x.shape[1])
    assert torch.equal(enc.z_pos.flatten(0, 1), direct.z_pos)
    assert enc.attr_glimpses.min() < 0  # the glimpses are cut from 2x - 1


def test_normalize_rgb_loss_compares_in_minus_one_one():
    m = _model(normalize_rgb=True)
    x = _frames()
    with torch.no_grad():
        out = m(x, deterministic=True)
    assert out.rec.min() < 0  # tanh colours
    _, logs = elbo(out, x, m.cfg.particles, LossConfig(use_done_mask=False))
    sse = ((2 * x - 1 - out.rec) ** 2).flatten(2).sum(-1)  # [B, F]; n_s = 1, beta_dyn_rec = 1
    assert float(logs["loss_rec"]) == pytest.approx(float(sse.sum(1).mean()), rel=1e-6)
    mse = ((2 * x - 1 - out.rec) ** 2).mean()
    assert float(logs["psnr"]) == pytest.approx(float(-10 * torch.log10(mse)), rel=1e-6)


def test_normalize_rgb_rollout_frames_are_rgb():
    m = _model(normalize_rgb=True)
    x = _frames(f=4)
    roll = m.rollout(x, cond=2, horizon=2, mode="latent_action")
    assert roll.frames.min() >= 0 and roll.frames.max() <= 1
    out = m(x[:, :2], deterministic=True)  # the conditioning frames are reconstructions
    assert torch.allclose(roll.frames[:, :2], ((out.rec.clamp(-1, 1) + 1) / 2), atol=1e-5)


def test_without_normalize_rgb_pixels_pass_unchanged():
    m = _model()
    x = _frames()
    assert torch.equal(m.to_rgb(x), x)
    out = m(x, deterministic=True)
    assert out.rec.min() >= 0
