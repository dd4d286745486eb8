"""`lpwm.particles.encoder.background_mask` and `model.particles.bg_mask_threshold`: the
background encoder sees the image without the squares of the rendered particles that are on."""
import torch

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


def test_the_encoder_passes_the_configured_threshold():
    import dataclasses

    from lpwm.config import ModelConfig, ParticleConfig, WorldConfig
    from lpwm.world_model import WorldModel
    p = ParticleConfig(image_size=32, patch_size=4, n_particles=64, n_render=8, anchor_s=0.25,
                       obj_ch_mult=(1, 2), obj_ch_mult_prior=(1,), bg_ch_mult=(1, 2, 2),
                       obj_base_ch=8, obj_final_cnn_ch=8, bg_base_ch=8, bg_final_cnn_ch=8,
                       obj_res_from_fc=8, mlp_hidden_dim=32, init="torch")
    w = WorldConfig(horizon=2, dim=32, ctx_layers=1, ctx_heads=2, dyn_layers=1, dyn_heads=2)
    x = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    masks = {}
    for t in (0.0, 0.2, 0.99):
        torch.manual_seed(0)
        enc = WorldModel(ModelConfig(particles=dataclasses.replace(p, bg_mask_threshold=t),
                                     world=w)).eval().encoder
        with torch.no_grad():
            masks[t] = enc(x, deterministic=True).bg_enc_mask
    # at 0 every rendered particle's square is masked, at 0.99 none (z_t < 1 always)
    assert masks[0.99].min() == 1
    assert masks[0.0].sum() <= masks[0.2].sum() <= masks[0.99].sum()
    assert masks[0.0].sum() < masks[0.99].sum()
