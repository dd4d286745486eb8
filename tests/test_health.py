"""Training-health signals: the model's particle logs and the warnings `lpwm train` prints."""
from __future__ import annotations

import torch

from lpwm.models import build_model
from lpwm.presets import get_preset
from lpwm.train.monitor import HealthWatch
from lpwm.types import Batch
from lpwm.world_model import particle_health


def test_health_watch_warns_on_changes_only():
    w = HealthWatch(grace=100, n_render=6)
    assert w.check(50, {"rendered_on": 0.0, "fg_gain": 0.0}) == []  # still in the grace period
    assert w.check(100, {"rendered_on": 3.0, "fg_gain": 0.3}) == []
    off = w.check(110, {"rendered_on": 0.2, "fg_gain": 0.0})
    assert len(off) == 1 and "switched off" in off[0] and "transparency_warmup" in off[0]
    assert w.check(120, {"rendered_on": 0.1, "fg_gain": 0.0}) == []  # said once
    swallowed = w.check(130, {"rendered_on": 4.0, "fg_gain": 0.01})
    assert len(swallowed) == 1 and "swallows" in swallowed[0]
    back = w.check(140, {"rendered_on": 4.0, "fg_gain": 0.2})
    assert len(back) == 1 and "again" in back[0]
    assert w.check(150, {"loss": 1.0}) == []  # models without the signals


def test_particle_health_matches_a_direct_computation():
    torch.manual_seed(0)
    cfg = get_preset("tiny").model
    model = build_model(cfg).eval()
    x = torch.rand(2, cfg.world.horizon + 1, 3, 32, 32)
    with torch.no_grad():
        out = model(x, deterministic=True)
        h = particle_health(out, x)
    r = out.render
    err_bg = ((r.bg - x) ** 2).sum()
    err = ((out.rec - x) ** 2).sum()
    assert torch.allclose(h["fg_gain"], 1 - err / err_bg)
    assert torch.allclose(h["fg_area"], (1 - r.bg_mask).mean())
    transp = out.post.z_transp[..., 0]
    on = torch.stack([transp[b, f, out.post.render_idx[b, f]] > 0.5
                      for b in range(2) for f in range(x.shape[1])])
    assert torch.allclose(h["rendered_on"], on.float().sum(-1).mean())


def test_compute_loss_logs_the_health_signals():
    torch.manual_seed(0)
    cfg = get_preset("tiny")
    model = build_model(cfg.model)
    frames = torch.randint(0, 255, (2, cfg.model.world.horizon + 1, 1, 32, 32, 3), dtype=torch.uint8)
    _, logs = model.compute_loss(Batch(frames=frames), cfg.loss)
    assert {"rendered_on", "fg_area", "fg_gain"} <= set(logs)
    assert 0 <= logs["rendered_on"] <= cfg.model.particles.n_render


def test_health_watch_warns_when_the_latent_actions_collapse():
    w = HealthWatch(grace=100, n_render=6)
    ok = {"rendered_on": 3.0, "fg_gain": 0.3}
    assert w.check(50, {**ok, "loss_kl_context": 0.001}) == []  # grace period
    assert w.check(100, {**ok, "loss_kl_context": 4.0}) == []
    assert w.check(110, {**ok, "loss_kl_context": 0.0}) == []  # no latent actions trained
    collapsed = w.check(120, {**ok, "loss_kl_context": 0.01})
    assert len(collapsed) == 1 and "collapsed" in collapsed[0] and "ctx_kl_scale" in collapsed[0]
    assert w.check(130, {**ok, "loss_kl_context": 0.2}) == []  # not yet back above 10x
    back = w.check(140, {**ok, "loss_kl_context": 0.8})
    assert len(back) == 1 and "again" in back[0]
    # both watches speak in one check
    both = w.check(150, {"rendered_on": 0.1, "fg_gain": 0.0, "loss_kl_context": 0.01})
    assert len(both) == 2 and "switched off" in both[0] and "collapsed" in both[1]
