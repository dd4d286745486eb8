"""`lpwm.types.ParticleState`: indexing, concatenation and map over the six fields, the states
the encoder and the dynamics hand out, and a rollout assembled from them step by step."""
import dataclasses

import pytest
import torch
from test_rollout_cache import _model  # a small model whose every block does something

from lpwm.rollout import rollout
from lpwm.types import ParticleState


def _state(b=2, t=5, m=3, d_obj=4, d_bg=6, seed=0) -> ParticleState:
    g = torch.Generator().manual_seed(seed)
    return ParticleState(pos=torch.randn(b, t, m, 2, generator=g),
                         scale=torch.randn(b, t, m, 2, generator=g),
                         transp=torch.rand(b, t, m, 1, generator=g),
                         depth=torch.randn(b, t, m, 1, generator=g),
                         feat=torch.randn(b, t, m, d_obj, generator=g),
                         bg=torch.randn(b, t, d_bg, generator=g))


def test_fields_are_the_canonical_order():
    assert tuple(f.name for f in dataclasses.fields(ParticleState)) == ParticleState.FIELDS
    assert ParticleState.FIELDS == ("pos", "scale", "transp", "depth", "feat", "bg")
    assert ParticleState.PARTICLE_FIELDS == ParticleState.FIELDS[:5]
    s = _state()
    assert all(a is getattr(s, f) for a, f in zip(s.tensors(), s.FIELDS, strict=True))


def test_indexing_slices_batch_and_time_of_every_field():
    s = _state()
    for index in ((slice(None), slice(1, 4)), (slice(None), -1), 0, (slice(1, 2), slice(None, 2))):
        part = s[index]
        for f in s.FIELDS:
            assert torch.equal(getattr(part, f), getattr(s, f)[index]), (index, f)
    assert s[:, 1:4].n_frames == 3 and s[:, 1:4].bg.shape == (2, 3, 6)
    assert s[:, -1].pos.shape == (2, 3, 2) and s[:, -1].bg.shape == (2, 6)
    one = s[:, -1][:, None]  # a frame with its time axis back
    assert all(torch.equal(x, y) for x, y in zip(one.tensors(), s[:, -1:].tensors(), strict=True))
    for bad in ((slice(None), slice(None), 0), (Ellipsis, 0), (0, Ellipsis)):
        with pytest.raises(IndexError, match="batch and time"):
            s[bad]


def test_item_assignment_writes_frames_in_place():
    s, other = _state(), _state(t=2, seed=1)
    keep = s.map(torch.clone)
    s[:, 1:3] = other
    for f in s.FIELDS:
        got, before, new = getattr(s, f), getattr(keep, f), getattr(other, f)
        assert torch.equal(got[:, 1:3], new), f
        assert torch.equal(got[:, :1], before[:, :1]) and torch.equal(got[:, 3:], before[:, 3:]), f
    with pytest.raises(IndexError):
        s[:, 0, 0] = other[:, 0]


def test_cat_over_time_and_batch():
    a, b = _state(t=2, seed=1), _state(t=3, seed=2)
    joined = ParticleState.cat([a, b])
    assert joined.n_frames == 5
    for f in a.FIELDS:
        assert torch.equal(getattr(joined, f), torch.cat([getattr(a, f), getattr(b, f)], 1)), f
    # a state split over time and joined again is the state
    s = _state()
    back = ParticleState.cat([s[:, :2], s[:, 2:3], s[:, 3:]])
    assert all(torch.equal(x, y) for x, y in zip(back.tensors(), s.tensors(), strict=True))
    both = ParticleState.cat([a, _state(b=1, t=2, seed=3)], dim=0)
    assert both.pos.shape == (3, 2, 3, 2) and both.bg.shape == (3, 2, 6)
    with pytest.raises(ValueError, match="dim=2"):
        ParticleState.cat([a, a], dim=2)
    with pytest.raises(ValueError, match="no states"):
        ParticleState.cat([])


def test_map_detach_and_to():
    s = _state().map(lambda t: t.requires_grad_())
    doubled = s.map(lambda t: 2 * t)
    assert all(torch.equal(x, 2 * y) for x, y in zip(doubled.tensors(), s.tensors(), strict=True))
    assert all(t.requires_grad for t in doubled.tensors())
    assert not any(t.requires_grad for t in doubled.detach().tensors())
    moved = s.detach().to("meta")
    assert all(t.device.type == "meta" for t in moved.tensors())
    assert moved.feat.shape == s.feat.shape


@torch.no_grad()
def test_encoding_and_dynamics_states():
    model = _model()
    x = torch.rand(2, 3, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    enc = model.encode(x, deterministic=True)
    st = enc.state
    for f in st.FIELDS:
        assert getattr(st, f) is getattr(enc, "z_" + f), f
    d = model.dynamics(st[:, :-1], model.context(st).post_mu[:, 1:])
    nxt = d.mean()
    assert nxt.pos is d.pos_mu and nxt.feat is d.feat_mu and nxt.bg is d.bg_mu
    assert nxt.scale is d.scale_mu and nxt.depth is d.depth_mu
    torch.testing.assert_close(nxt.transp[..., 0], d.transp_a / (d.transp_a + d.transp_b),
                               rtol=0, atol=0)


@torch.no_grad()
@pytest.mark.parametrize("mode", ["policy", "latent_action"])
def test_rollout_is_the_step_by_step_loop(mode):
    """The plain rollout's state and latent actions equal a loop written here from the
    definition (docs/reference.md §5): the encoder's means on the conditioning frames, then per
    step the latent action of the last <= T frames (the latent policy's mean, or the inverse
    head's on the ground truth's last <= T+1 frames) and the dynamics' means after them."""
    model = _model()
    T, cond, horizon = model.cfg.world.horizon, 2, 5  # 7 frames > T = 3: the window slides
    clip = torch.rand(2, cond + horizon, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    if mode == "policy":
        clip = clip[:, :cond]
    got = rollout(model, clip, cond, horizon, mode, True, None, None, None, use_cache=False)

    gt = model.encode(clip, deterministic=True).state
    frames = [gt[:, n] for n in range(cond)]
    z = list(model.context(gt[:, :cond]).post_mu[:, 1:cond].unbind(1))
    for n in range(cond - 1, cond + horizon - 1):
        lo = max(0, n + 1 - T)
        if mode == "policy":
            past = ParticleState.cat([f[:, None] for f in frames[lo:]])
            z.append(model.context(past).prior_mu[:, -1])
        else:
            z.append(model.context(gt[:, max(0, n + 1 - T):n + 2]).post_mu[:, -1])
        past = ParticleState.cat([f[:, None] for f in frames[lo:n + 1]])
        d = model.dynamics(past, torch.stack(z[lo:n + 1], 1)).last()
        a, b = d.transp_a[:, 0], d.transp_b[:, 0]
        frames.append(ParticleState(pos=d.pos_mu[:, 0], scale=d.scale_mu[:, 0],
                                    transp=(a / (a + b))[..., None], depth=d.depth_mu[:, 0],
                                    feat=d.feat_mu[:, 0], bg=d.bg_mu[:, 0]))
    for f in ParticleState.FIELDS:
        want = torch.stack([getattr(s, f) for s in frames], 1)
        assert torch.equal(getattr(got.state, f), want), f
    assert torch.equal(got.z_context, torch.stack(z, 1))
    assert got.frames.shape == (2, cond + horizon, 3, 32, 32)
