"""`model.particles.rgb_skip`: linear colour paths around the glimpse and background CNNs
(lpwm.particles.rgb_skip). They start at zero (the model computes what it would without them),
carry a colour's level that GroupNorm hides, and exist only when asked for."""
import dataclasses

import torch
import torch.nn.functional as F

from lpwm.config import ModelConfig, ParticleConfig, WorldConfig
from lpwm.nn.cnn import CNNDecoder
from lpwm.particles.rgb_skip import ColourOut, PooledColour, masked_cell_colour
from lpwm.presets import get_preset
from lpwm.world_model import WorldModel

P = ParticleConfig(image_size=32, patch_size=4, n_particles=64, n_render=8, anchor_s=0.25,
                   obj_ch_mult=(1, 2), obj_ch_mult_prior=(1,), bg_ch_mult=(1, 2, 2),
                   obj_base_ch=8, obj_final_cnn_ch=8, bg_base_ch=8, bg_final_cnn_ch=8,
                   obj_res_from_fc=8, mlp_hidden_dim=32, bg_latent="map", bg_feat_dim=192,
                   init="torch")
W = WorldConfig(horizon=2, dim=32, ctx_layers=1, ctx_heads=2, dyn_layers=1, dyn_heads=2)
CLIP = torch.rand(2, 3, 3, 32, 32, generator=torch.Generator().manual_seed(1))


def _model(**particles) -> WorldModel:
    """The small model above with `particles` changed, from seed 0, in eval mode."""
    cfg = ModelConfig(particles=dataclasses.replace(P, **particles), world=W)
    torch.manual_seed(0)
    return WorldModel(cfg).eval()


def test_groupnorm_hides_a_uniform_colours_level_without_the_path():
    # the reason for the option: a plain decoder renders a uniform map of c and of 3c alike
    torch.manual_seed(0)
    dec = CNNDecoder(3, 8, (1, 2), 3, pad_mode="replicate")
    colour = torch.tensor([0.2, -0.1, 0.3]).reshape(1, 3, 1, 1)
    base = colour.expand(1, 3, 8, 8)
    with torch.no_grad():
        for m in dec.modules():  # no biases: the normalised features are then scale-free
            if isinstance(m, torch.nn.Conv2d):
                m.bias.zero_()
        assert torch.allclose(dec(base), dec(3 * base), atol=1e-5)
    skip = ColourOut(3, 3)
    with torch.no_grad():
        skip.proj.weight.copy_(torch.eye(3).reshape(3, 3, 1, 1))
    out1, out3 = dec(base) + skip(base, (16, 16)), dec(3 * base) + skip(3 * base, (16, 16))
    assert torch.allclose(out3 - out1, 2 * colour.expand(1, 3, 16, 16), atol=1e-5)


def test_the_paths_start_at_zero_so_the_model_computes_what_it_would_without_them():
    with_skip, plain = _model(rgb_skip="zero"), _model()
    extra = set(with_skip.state_dict()) - set(plain.state_dict())
    assert extra and all(".rgb_skip." in k for k in extra)
    assert set(plain.state_dict()) <= set(with_skip.state_dict())
    assert all(with_skip.state_dict()[k].abs().sum() == 0 for k in extra)
    with_skip.load_state_dict(plain.state_dict(), strict=False)
    x = CLIP
    a, b = with_skip(x, deterministic=True), plain(x, deterministic=True)
    assert torch.equal(a.rec, b.rec)
    assert torch.equal(a.post.bg_mu, b.post.bg_mu) and torch.equal(a.post.feat_mu, b.post.feat_mu)


def test_reference_initialisation_keeps_the_paths_start():
    m = _model(rgb_skip="zero", init="reference")
    skips = [p for n, p in m.named_parameters() if ".rgb_skip." in n]
    assert len(skips) == 8 and all(p.abs().sum() == 0 for p in skips)
    a, b = _model(rgb_skip="identity", init="reference"), _model(rgb_skip="identity")
    for (n, p), (_, q) in zip(a.named_parameters(), b.named_parameters(), strict=True):
        if ".rgb_skip." in n:
            assert torch.equal(p, q), n


def test_every_path_gets_a_gradient():
    m = _model(rgb_skip="zero").train()
    out = m(CLIP, deterministic=False)
    out.rec.square().mean().backward()
    names = [n for n, p in m.named_parameters() if ".rgb_skip." in n and p.grad is not None
             and p.grad.abs().sum() > 0]
    for part in ("particle_features_enc", "bg_encoder", "particle_dec", "bg_dec"):
        assert any(part in n for n in names), (part, names)


def test_masked_cell_colour_is_the_mean_of_the_unmasked_pixels():
    x = torch.rand(2, 3, 8, 8)
    mask = (torch.rand(2, 1, 8, 8) > 0.3).float()
    mask[0, :, :4, :4] = 0  # cell (0, 0) of image 0 fully masked
    cells = masked_cell_colour(x * mask, mask, 2)
    assert cells.shape == (2, 4, 2, 2)
    i, j = 1, 1
    m = mask[1, 0, 4:, 4:]
    want = (x[1, :, 4:, 4:] * m).sum((-1, -2)) / m.sum()
    assert torch.allclose(cells[1, :3, i, j], want, atol=1e-6)
    assert torch.allclose(cells[1, 3, i, j], m.mean())
    assert torch.equal(cells[0, :, 0, 0], torch.zeros(4))


def test_pooled_colour_maps_cells_to_the_latent_layout():
    # a 1x1 conv per cell, flattened channel-major as the CNN path's `to_latent`
    p = PooledColour(3, 4, 2 * 16, map_cells=True)
    with torch.no_grad():
        p.proj.weight.zero_()
        p.proj.weight[0, 1] = 1.0  # latent channel 0 = the cell's mean green
    x = torch.rand(1, 3, 8, 8)
    z = p(x)
    assert z.shape == (1, 32)
    assert torch.allclose(z[0, :16], F.avg_pool2d(x, 2)[0, 1].flatten(), atol=1e-6)
    assert torch.equal(z[0, 16:], torch.zeros(16))
    assert PooledColour(3, 4, 5, map_cells=False)(x).shape == (1, 5)


def test_identity_start_turns_a_background_map_into_its_cells_colours():
    # the paths alone (the CNNs' contributions set to zero): encode, then decode the image's
    # 4x4-pixel cell colours (bilinearly between cell centres, through the sigmoid)
    m = _model(rgb_skip="identity")
    enc, dec = m.encoder.bg_encoder, m.decoder.bg_dec
    with torch.no_grad():
        enc.to_latent.weight.zero_(), enc.to_latent.bias.zero_()
        dec.cnn.conv_out.weight.zero_(), dec.cnn.conv_out.bias.zero_()
    cells = torch.rand(2, 3, 8, 8) * 0.4 + 0.3
    x = F.interpolate(cells, scale_factor=4, mode="nearest")
    z = enc(x, torch.ones(2, 1, 32, 32))
    torch.testing.assert_close(z, (4 * (cells - 0.5)).flatten(1))
    out = dec(z)
    logits = F.interpolate(4 * (cells - 0.5), scale_factor=4, mode="bilinear")
    torch.testing.assert_close(out, torch.sigmoid(logits))
    # near 0.5 the sigmoid of 4 (c - 0.5) is about c: a uniform colour comes back closely
    colour = torch.tensor([0.3, 0.5, 0.7]).reshape(1, 3, 1, 1).expand(1, 3, 32, 32)
    assert (dec(enc(colour, torch.ones(1, 1, 32, 32))) - colour).abs().max() < 0.02
    # the glimpse paths start at zero in this mode too
    assert m.decoder.particle_dec.rgb_skip.proj.weight.abs().sum() == 0
    assert m.encoder.particle_features_enc.rgb_skip.proj.weight.abs().sum() == 0


def test_rgb_skip_is_checked_and_off_in_the_reference_presets():
    import pytest

    from lpwm.config import ConfigError
    with pytest.raises(ConfigError, match="rgb_skip"):
        dataclasses.replace(P, rgb_skip="yes").validate("model.particles")
    for name in ("tiny-reference", "tiny-v1", "small-reference"):
        assert get_preset(name).model.particles.rgb_skip == "none"


def test_a_coarser_background_colour_path_pools_over_larger_cells():
    # rgb_skip_bg_side=2 on the 8x8 map: each map cell gets the mean colour of its 16x16-pixel
    # block, so a 4-px square of another colour moves its block's cells by a sixteenth only
    m = _model(rgb_skip="identity", rgb_skip_bg_side=2)
    enc = m.encoder.bg_encoder
    with torch.no_grad():
        enc.to_latent.weight.zero_(), enc.to_latent.bias.zero_()
    x = torch.full((1, 3, 32, 32), 0.5)
    x[..., 4:8, 4:8] = 1.0
    z = enc(x, torch.ones(1, 1, 32, 32)).reshape(1, 3, 8, 8)
    block = x[..., :16, :16].mean((-1, -2))  # [1, 3]
    torch.testing.assert_close(z[..., :4, :4], (4 * (block - 0.5))[..., None, None].expand(1, 3, 4, 4))
    torch.testing.assert_close(z[..., 4:, 4:], torch.zeros(1, 3, 4, 4))
    # the map's own side (the default) sees the square in its cell
    fine = _model(rgb_skip="identity").encoder.bg_encoder
    with torch.no_grad():
        fine.to_latent.weight.zero_(), fine.to_latent.bias.zero_()
    assert fine(x, torch.ones(1, 1, 32, 32)).reshape(1, 3, 8, 8)[0, 0, 1, 1] == 4 * 0.5


def test_rgb_skip_bg_side_and_bg_mask_threshold_are_checked():
    import pytest

    from lpwm.config import ConfigError
    for bad in (dict(rgb_skip="identity", rgb_skip_bg_side=3), dict(rgb_skip_bg_side=2),
                dict(rgb_skip="identity", rgb_skip_bg_side=-2), dict(bg_mask_threshold=1.0),
                dict(bg_mask_threshold=-0.1)):
        with pytest.raises(ConfigError, match="rgb_skip_bg_side|bg_mask_threshold"):
            dataclasses.replace(P, **bad).validate("model.particles")
    for name in ("tiny-reference", "tiny", "small-reference"):
        p = get_preset(name).model.particles
        assert (p.rgb_skip_bg_side, p.bg_mask_threshold) == (0, 0.2)
