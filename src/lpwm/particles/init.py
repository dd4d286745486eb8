"""Initial weights of the particle CNNs as the reference sets them (docs/reference.md, "Modules").

Every conv of the foreground networks (keypoint proposals, attribute and appearance encoders,
the particle attention's image-context CNN, the glimpse decoder) starts from N(0, 0.02²), every
conv of the background encoder and decoder from N(0, 0.005²), all conv biases at 0, and the
proposal CNN's last conv at the constant -0.02 (flat heatmaps, so the first keypoints sit at the
patch centres). Linear layers keep PyTorch's default. Loaded weights replace all of this, so it
matters only for training from scratch (`model.particles.init`), where it keeps the particles on
in the first steps more often than PyTorch's default does (docs/training.md, "Recipe").
"""
from __future__ import annotations

from torch import nn

from lpwm.particles.rgb_skip import ColourOut, PooledColour

FG_STD = 0.02
BG_STD = 0.005


def _normal_convs(module: nn.Module, std: float) -> None:
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.normal_(m.weight, 0.0, std)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def reference_conv_init(encoder: nn.Module, decoder: nn.Module) -> None:
    """Re-initialise the convs of a `ParticleEncoder` and a `ParticleDecoder` in place."""
    for part in (encoder.prior_encoder, encoder.particle_attribute_enc,
                 encoder.particle_features_enc, encoder.particle_inter_enc, decoder.particle_dec):
        _normal_convs(part, FG_STD)
    for part in (encoder.bg_encoder, decoder.bg_dec):
        _normal_convs(part, BG_STD)
    for part in list(encoder.modules()) + list(decoder.modules()):
        if isinstance(part, (PooledColour, ColourOut)):  # `rgb_skip` keeps its own start
            part.reset()
    last = encoder.prior_encoder.enc.conv_out
    nn.init.constant_(last.weight, -FG_STD)
    if last.bias is not None:
        nn.init.zeros_(last.bias)
