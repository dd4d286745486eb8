"""The box renderer (particles/decoder.py `render_boxes`) against the plain full-canvas version
(`place_glimpses` + `composite`): same outputs and gradients, boxes that hold every glimpse."""
import pytest
import torch

from lpwm.particles.decoder import (
    ParticleDecoder,
    box_origins,
    box_side,
    composite,
    place_glimpses,
    render_boxes,
)
from lpwm.presets import get_preset
from lpwm.types import ParticleState


def _inputs(seed: int, n=3, l=6, s=8, h=32, scale_shift=-1.0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    gl = torch.rand(n, l, 4, s, s, generator=g, dtype=dtype)
    pos = torch.rand(n, l, 2, generator=g, dtype=dtype) * 2.6 - 1.3  # some partly off the canvas
    scale = torch.randn(n, l, 2, generator=g, dtype=dtype) + scale_shift
    transp = torch.rand(n, l, 1, generator=g, dtype=dtype)
    depth = torch.randn(n, l, 1, generator=g, dtype=dtype)
    bg = torch.rand(n, 3, h, h, generator=g, dtype=dtype)
    return gl, pos, scale, transp, depth, bg


def _plain(gl, pos, scale, transp, depth, bg):
    return composite(place_glimpses(gl, pos, scale, bg.shape[-1]), transp, depth, bg)


@pytest.mark.parametrize("scale_shift", [-3.0, -1.0, 0.5, 4.0])  # tiny .. full-canvas boxes
def test_forward_equal(scale_shift):
    args = _inputs(0, scale_shift=scale_shift)
    for a, b in zip(_plain(*args), render_boxes(*args), strict=True):
        assert a.shape == b.shape
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-6)


def test_gradients_equal():
    args = _inputs(1, dtype=torch.float64)
    grads = []
    for fn in (_plain, render_boxes):
        xs = [t.clone().requires_grad_() for t in args]
        rec, masks, bg_mask, fg = fn(*xs)
        w = torch.linspace(-1, 1, rec.numel(), dtype=rec.dtype).view_as(rec)
        ((rec * w).sum() + (masks ** 2).sum() + 0.3 * bg_mask.sum() + (fg ** 2).sum()).backward()
        grads.append([x.grad for x in xs])
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)


def test_boxes_hold_every_glimpse():
    """All of a glimpse's non-zero canvas pixels lie inside its box."""
    gl, pos, scale, *_ = _inputs(2, n=4, l=8)
    gl = torch.ones_like(gl)  # non-zero everywhere on the glimpse's support
    h = 32
    canvas = place_glimpses(gl, pos, scale, h)[:, :, 0]  # [N, L, H, W]
    side = box_side(scale, gl.shape[-1], h)
    org = box_origins(pos, scale, gl.shape[-1], h, side)
    inside = torch.zeros_like(canvas, dtype=torch.bool)
    for i in range(canvas.shape[0]):
        for j in range(canvas.shape[1]):
            r, c = org[i, j].tolist()
            inside[i, j, r:r + side, c:c + side] = True
    assert canvas[~inside].abs().max() == 0
    assert 0 < side <= h


def test_box_side_non_finite_falls_back_to_canvas():
    scale = torch.full((1, 2, 2), float("nan"))
    assert box_side(scale, 8, 32) == 32


def test_decoder_modes_agree():
    cfg = get_preset("tiny").model.particles
    torch.manual_seed(0)
    dec = ParticleDecoder(cfg).eval()
    n, l = 2, cfg.n_render
    state = ParticleState(pos=torch.rand(n, l, 2) * 2 - 1, scale=torch.randn(n, l, 2) - 1,
                          transp=torch.rand(n, l, 1), depth=torch.randn(n, l, 1),
                          feat=torch.randn(n, l, cfg.feat_dim), bg=torch.randn(n, cfg.bg_feat_dim))
    with torch.no_grad():
        box = dec(state)
        dec.render_mode = "canvas"
        plain = dec(state)
    for name in ("rec", "alpha_masks", "bg_mask", "fg", "bg", "glimpses"):
        torch.testing.assert_close(getattr(box, name), getattr(plain, name), rtol=1e-6, atol=1e-6)


def test_bad_render_mode():
    with pytest.raises(ValueError, match="render_mode"):
        ParticleDecoder(get_preset("tiny").model.particles, render_mode="tiles")
