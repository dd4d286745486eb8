"""`lpwm.particles.encoder.background_mask` and `model.particles.bg_mask_threshold`: the
background encoder sees the image without the squares of the rendered particles that are on."""
import torch

from lpwm.config import ParticleConfig
from lpwm.particles.encoder import background_mask


def test_only_particles_above_the_threshold_mask_their_square():
    pos = torch.tensor([[[-0.5, -0.5], [0.5, 0.5]]])  # two particles, normalised (y, x) or (x, y)
    transp = torch.tensor([[[0.9], [0.1]]])
    ref = background_mask(pos, transp, 32, 8)  # the reference's 0.2
    assert ref.shape == (1, 1, 32, 32)
    assert ref.sum() == 32 * 32 - 8 * 8  # one 8x8 square masked
    assert ref[0, 0, 4:12, 4:12].sum() == 0 and ref[0, 0, 20:28, 20:28].sum() == 8 * 8
    every = background_mask(pos, transp, 32, 8, threshold=0.0)
    assert every.sum() == 32 * 32 - 2 * 8 * 8
    assert every[0, 0, 20:28, 20:28].sum() == 0
    none = background_mask(pos, transp, 32, 8, threshold=0.95)
    assert none.sum() == 32 * 32


def _encoder_masks(field: str, values, **fields):
    """The background encoder's masks of a small model built with each value of one field."""
    import dataclasses

    from lpwm.config import ModelConfig, WorldConfig
    from lpwm.world_model import WorldModel
    w = WorldConfig(horizon=2, dim=32, ctx_layers=1, ctx_heads=2, dyn_layers=1, dyn_heads=2)
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    out = {}
    for v in values:
        torch.manual_seed(0)
        cfg = dataclasses.replace(_P, **fields, **{field: v})
        enc = WorldModel(ModelConfig(particles=cfg, world=w)).eval().encoder
        with torch.no_grad():
            out[v] = enc(x, deterministic=True)
    return out


_P = ParticleConfig(image_size=32, patch_size=4, n_particles=64, n_render=8, anchor_s=0.25,
                    obj_ch_mult=(1, 2), obj_ch_mult_prior=(1,), bg_ch_mult=(1, 2, 2),
                    obj_base_ch=8, obj_final_cnn_ch=8, bg_base_ch=8, bg_final_cnn_ch=8,
                    obj_res_from_fc=8, mlp_hidden_dim=32, init="torch")


def test_the_encoder_passes_the_configured_threshold():
    masks = {t: e.bg_enc_mask for t, e in _encoder_masks("bg_mask_threshold", (0.0, 0.2, 0.99)).items()}
    # at 0 every rendered particle's square is masked, at 0.99 none (z_t < 1 always)
    assert masks[0.99].min() == 1
    assert masks[0.0].sum() <= masks[0.2].sum() <= masks[0.99].sum()
    assert masks[0.0].sum() < masks[0.99].sum()


def test_a_smaller_mask_side_hides_the_centred_square_of_that_side():
    pos = torch.tensor([[[-0.5, -0.5]]])  # centre at pixel 8 of 32 (between pixels 7 and 8)
    transp = torch.tensor([[[0.9]]])
    four = background_mask(pos, transp, 32, 4)
    assert four.sum() == 32 * 32 - 4 * 4
    assert four[0, 0, 6:10, 6:10].sum() == 0  # centred where the 8x8 square of S = 8 is
    assert background_mask(pos, transp, 32, 8)[0, 0, 4:12, 4:12].sum() == 0


def test_the_encoder_passes_the_configured_mask_side():
    import dataclasses

    import pytest

    from lpwm.config import ConfigError
    out = _encoder_masks("bg_mask_side", (0, 8, 4), bg_mask_threshold=0.0)
    assert torch.equal(out[0].bg_enc_mask, out[8].bg_enc_mask)  # 0 = the glimpse side, 8 px
    pos = out[4].z_pos.gather(1, out[4].render_idx[..., None].expand(-1, -1, 2))
    expect = background_mask(pos, torch.ones_like(pos[..., :1]), 32, 4, threshold=0.0)
    assert torch.equal(out[4].bg_enc_mask, expect)
    assert out[4].bg_enc_mask.sum() > out[8].bg_enc_mask.sum()
    with pytest.raises(ConfigError, match="bg_mask_side=40 must be in"):
        dataclasses.replace(_P, bg_mask_threshold=0.0, bg_mask_side=40).validate("model.particles")
