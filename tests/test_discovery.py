"""Object discovery (lpwm.eval.discovery) and the generators' object masks it reads."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from lpwm.data.format import write_dataset
from lpwm.data.generators import balls, physics2d, sprites
from lpwm.data.generators.common import episode_rngs
from lpwm.eval import discovery
from lpwm.types import ParticleState


def _sprites(n=2, frames=6, size=32, seed=0, **opts):
    return [sprites.make_episode(rng, frames, size, **opts) for rng in episode_rngs(seed, n)]


def test_sprites_episode_fields_and_determinism():
    a, b = _sprites(seed=3), _sprites(seed=3)
    ep = a[0]
    assert ep.frames.shape == (6, 1, 32, 32, 3) and ep.frames.dtype == np.uint8
    assert ep.states.shape == (6, 5, 7)
    n = len(ep.meta["shapes"])
    assert 3 <= n <= 5 and (ep.states[:, :n, 6] == 1).all() and (ep.states[:, n:] == 0).all()
    assert np.array_equal(a[1].frames, b[1].frames)
    assert not np.array_equal(_sprites(seed=4)[0].frames, ep.frames)
    # the background is textured: no single colour explains it
    bg = sprites.background(np.random.default_rng(0), 32, 0.18, 0.03)
    assert bg.std((0, 1)).min() > 0.03


def test_sprites_masks_are_where_the_sprites_are_drawn():
    ep = _sprites(n=1, frames=4, n_sprites=3)[0]
    masks = sprites.object_masks(ep.states, ep.meta, 32)
    assert masks.shape == (4, 3, 32, 32)
    assert not (masks.sum(1) > 1).any()  # visible pixels belong to one sprite at most
    colours = np.array(ep.meta["colors"]) * 255
    for t in range(4):
        for i in range(3):
            px = ep.frames[t, 0][masks[t, i]].astype(float)
            if len(px) > 4:  # the inner pixels carry the sprite's colour (edges are blended)
                assert np.median(np.abs(px - colours[i]).max(-1)) < 40
    # the background is static: 2 px outside every mask, frames 0 and 3 agree exactly
    grown = masks.any(1)
    for _ in range(2):
        grown = grown | np.roll(grown, 1, 1) | np.roll(grown, -1, 1) | np.roll(grown, 1, 2) \
            | np.roll(grown, -1, 2)
    free = ~grown[0] & ~grown[3]
    assert free.sum() > 200
    assert np.array_equal(ep.frames[0, 0][free], ep.frames[3, 0][free])


def test_sprites_options_are_checked():
    with pytest.raises(ValueError, match="n_sprites"):
        _sprites(n_sprites=[4, 2])
    with pytest.raises(ValueError, match="radius"):
        _sprites(radius_min=0.3, radius_max=0.2)
    with pytest.raises(ValueError, match="unknown option"):
        _sprites(colour="red")


def test_balls_and_physics2d_masks_match_the_rendered_frames():
    ep = balls.tiny_episodes(1, 5, 32, seed=1, shapes="mixed")[0]
    m = balls.object_masks(ep.states, ep.meta, 32)
    drawn = ep.frames[:, 0].max(-1) > 127  # black background, bright objects
    assert m.shape == (5, 3, 32, 32)
    inter, union = (m.any(1) & drawn).sum(), (m.any(1) | drawn).sum()
    assert inter / union > 0.8
    # physics2d: discs from the states; absent balls are empty
    st = np.zeros((2, 3, 7), np.float32)
    st[:, 0] = (0.0, 0.0, 0, 0, 0.25, 0, 1)
    st[:, 1] = (0.5, 0.5, 0, 0, 0.25, 0, 0)  # present = 0
    d = physics2d.object_masks(st, {}, 16)
    assert d[:, 1].sum() == 0 and d[0, 0, 8, 8] and not d[0, 0, 0, 0]
    expected = np.pi * (0.25 * 8) ** 2
    assert abs(d[0, 0].sum() - expected) < 4


def test_match_frame_is_one_to_one():
    objects = np.array([[5.0, 5.0], [20.0, 20.0]])
    assert discovery.match_frame(objects, np.array([[5.5, 5.0]]), 3.0) == 1
    # one particle between two close objects counts once
    close = np.array([[5.0, 5.0], [6.0, 6.0]])
    assert discovery.match_frame(close, np.array([[5.5, 5.5]]), 3.0) == 1
    assert discovery.match_frame(objects, np.array([[5.0, 5.0], [19.0, 21.0]]), 3.0) == 2
    assert discovery.match_frame(objects, np.array([[12.0, 12.0]]), 3.0) == 0
    assert discovery.match_frame(objects, np.zeros((0, 2)), 3.0) == 0


class _Oracle(torch.nn.Module):
    """A stand-in particle model whose particles are the true sprites (or are off)."""

    def __init__(self, ep, on: bool, relabel: bool = False):
        super().__init__()
        self.ep, self.on, self.t, self.relabel = ep, on, 0, relabel

    def _relabelled(self, v, start):
        """v [F, N, ...] -> with relabel, frame f's rows rolled by start + f (each object gets
        another particle index in every frame)."""
        if not self.relabel:
            return v
        return torch.stack([torch.roll(v[f], start + f, 0) for f in range(v.shape[0])])

    def encode(self, x, deterministic=True):
        from types import SimpleNamespace

        f = x.shape[1]
        st = self._relabelled(torch.from_numpy(self.ep.states[self.t:self.t + f]), self.t)  # [F, N, 7]
        self.t += f
        n = st.shape[1]
        transp = torch.full((1, f, n, 1), 1.0 if self.on else 0.0)
        state = ParticleState(pos=st[None, :, :, :2], scale=st[None, :, :, 4:6], transp=transp,
                              depth=transp, feat=st[None], bg=transp)
        return SimpleNamespace(z_pos=state.pos, z_transp=transp, state=state,
                               render_idx=torch.arange(n).expand(1, f, n))

    def decode_selected(self, state, idx):
        from types import SimpleNamespace

        f, k = state.pos.shape[1:3]
        m = torch.from_numpy(sprites.object_masks(self.ep.states, self.ep.meta, 32))
        m = m[self.t - f:self.t].float()  # [F, N, H, W]
        n = len(self.ep.meta["shapes"])
        masks = torch.zeros(1, f, k, 1, 32, 32)
        masks[0, :, :n, 0] = m * (1.0 if self.on else 0.0)
        masks[0] = self._relabelled(masks[0], self.t - f)
        return SimpleNamespace(alpha_masks=masks, bg_mask=1 - masks.sum(2).clamp(max=1))


def test_object_discovery_counts_true_particles_and_nothing_else(tmp_path):
    eps = _sprites(n=2, frames=5)
    write_dataset(tmp_path / "d", {"test": eps})
    for on, expect in ((True, 1.0), (False, 0.0)):
        oracle = _SplitOracle(eps, on)
        res = discovery.object_discovery(oracle, tmp_path / "d", split="test")
        assert res.found == pytest.approx(expect, abs=0.02)
        assert res.fg_iou == pytest.approx(expect, abs=0.02)
        assert res.frames == 10 and res.objects > 0
        assert res.active_per_frame == pytest.approx(res.objects_per_frame if on else 0.0, abs=0.6)
        # every sprite missed with its particles off lies under a rendered particle that is off
        assert res.missed["off"] == pytest.approx(1.0 - expect, abs=0.02)
        assert sum(res.missed.values()) == pytest.approx(1.0 - res.found)
    # each sprite keeps its particle from frame to frame: kept is 1
    res = discovery.object_discovery(_SplitOracle(eps, True), tmp_path / "d", split="test")
    assert res.kept == 1.0 and 0 < res.kept_pairs < res.matched
    # the same particles, but another index holds each sprite in every frame: all found, none kept
    res = discovery.object_discovery(_SplitOracle(eps, True, relabel=True), tmp_path / "d",
                                     split="test")
    assert res.found == pytest.approx(1.0, abs=0.02)
    assert res.kept == 0.0 and res.kept_pairs > 0
    # nothing found: no pairs, and kept is undefined rather than a made-up number
    res = discovery.object_discovery(_SplitOracle(eps, False), tmp_path / "d", split="test")
    assert res.kept_pairs == 0 and res.kept is None


class _SplitOracle:
    """Walks the episodes of a split in order, one `_Oracle` each."""

    def __init__(self, eps, on, relabel=False):
        self.oracles = [_Oracle(ep, on, relabel) for ep in eps]
        self.i = 0

    def _current(self, frames):
        o = self.oracles[self.i]
        if o.t + frames > o.ep.length:
            self.i += 1
            o = self.oracles[self.i]
        return o

    def encode(self, x, deterministic=True):
        self._o = self._current(x.shape[1])
        return self._o.encode(x, deterministic)

    def decode_selected(self, *args):
        return self._o.decode_selected(*args)


def test_why_an_object_was_missed():
    centre = np.array([10.0, 10.0])
    rendered = np.array([[11.0, 10.0], [25.0, 25.0]])
    every = np.concatenate([rendered, [[10.0, 12.0]]])
    why = discovery._why_missed
    assert why(centre, rendered, np.array([True, False]), every, 3.0) == "taken"
    assert why(centre, rendered, np.array([False, True]), every, 3.0) == "off"
    far = rendered + 8
    assert why(centre, far, np.array([True, True]), np.concatenate([far, every[2:]]), 3.0) == "unrendered"
    assert why(centre, far, np.array([True, True]), far, 3.0) == "none"


def test_discovery_needs_a_generator_that_redraws(tmp_path):
    ep = _sprites(n=1, frames=3)[0]
    ep.meta = {"generator": "pusher"}
    with pytest.raises(discovery.DiscoveryUnavailable, match="pusher"):
        discovery.ground_truth(ep)
    ep.meta = {}
    with pytest.raises(discovery.DiscoveryUnavailable, match="no generator"):
        discovery.ground_truth(ep)
