"""The training recipe in the trainer (`lpwm.train.recipe`): the transparency and context-KL
warm-ups, the static stage and `train.static_dynamics`, the context KL's scale, fast mode and
bf16, the CPU allocator setting, torch.compile and the particle CNNs' memory mode, on the
stand-in model of tests/train_standin.py and the real presets."""
from __future__ import annotations

import json

import pytest
import torch
from torch import nn
from train_standin import (
    StandInModel,
    make_trainer,
    standin_config,
)

from lpwm.config import ConfigError

torch.set_num_threads(1)


class _StandInWithTransparency(StandInModel):
    """The stand-in with a particle-model-like transparency head whose output joins the loss."""

    def __init__(self):
        super().__init__()
        self.encoder = nn.Module()
        self.encoder.particle_attribute_enc = nn.Module()
        self.encoder.particle_attribute_enc.obj_on_head = nn.Sequential(
            nn.Linear(4, 4), nn.ReLU(), nn.Linear(4, 1, bias=False))

    def compute_loss(self, batch, loss_cfg, warmup: bool = False):
        loss, logs = super().compute_loss(batch, loss_cfg, warmup)
        head = self.encoder.particle_attribute_enc.obj_on_head
        return loss + head(torch.ones(2, 4)).pow(2).mean() + 1.0, logs


def test_transparency_warmup_holds_back_only_the_head_for_n_steps(tmp_path):
    torch.manual_seed(0)
    model = _StandInWithTransparency()
    last = model.encoder.particle_attribute_enc.obj_on_head[2].weight
    first = model.encoder.particle_attribute_enc.obj_on_head[0].weight
    start_last, start_first = last.detach().clone(), first.detach().clone()
    start_enc = model.enc.weight.detach().clone()
    trainer = make_trainer(tmp_path / "a", standin_config(steps=3, transparency_warmup=3), model=model)
    trainer.fit()
    assert torch.equal(last.detach(), start_last)  # held back for all three steps
    assert not torch.equal(first.detach(), start_first)  # the rest of the head trains
    assert not torch.equal(model.enc.weight.detach(), start_enc)
    assert last.requires_grad  # the option drops gradients, it does not freeze the parameter
    resumed = make_trainer(tmp_path / "a", resume=True, model=model, steps=4)
    resumed.fit()
    assert not torch.equal(last.detach(), start_last)  # step 4: released
    with pytest.raises(ConfigError, match="transparency_warmup must be >= 0"):
        standin_config(transparency_warmup=-1)
    with pytest.raises(ConfigError, match="needs a particle model"):
        make_trainer(tmp_path / "b", standin_config(transparency_warmup=2))  # the plain stand-in



class _StandInRecordingHead(_StandInWithTransparency):
    """Records, at each loss call, a copy of the transparency head's final weight."""

    def __init__(self):
        super().__init__()
        self.heads: list[torch.Tensor] = []

    def compute_loss(self, batch, loss_cfg, warmup: bool = False):
        self.heads.append(self.encoder.particle_attribute_enc.obj_on_head[2].weight.detach().clone())
        return super().compute_loss(batch, loss_cfg, warmup)


def test_transparency_static_holds_the_head_back_through_the_static_stage(tmp_path):
    """train.transparency_static: the head gets no update while the share-counted static stage
    lasts (steps 0-2 of 6 at static_share=0.5), then trains; the end note says so."""
    torch.manual_seed(0)
    model = _StandInRecordingHead()
    make_trainer(tmp_path / "a", standin_config(steps=6, static_share=0.5, transparency_static=True),
                 model=model).fit()
    start = model.heads[0]
    # the weights seen at the start of steps 0..5: unchanged through step 3's start, then moving
    assert [torch.equal(h, start) for h in model.heads] == [True] * 4 + [False] * 2
    records = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    ended = [r for r in records if r.get("kind") == "note" and "static stage" in str(r)]
    assert len(ended) == 1 and "transparency head" in json.dumps(ended[0])
    # with a step-counted stage and a longer warm-up, the longer of the two holds
    torch.manual_seed(0)  # a head whose ReLU layer is not dead on the constant input
    model = _StandInRecordingHead()
    make_trainer(tmp_path / "b", standin_config(steps=5, static_steps=1, transparency_warmup=3,
                                                transparency_static=True), model=model).fit()
    assert [torch.equal(h, model.heads[0]) for h in model.heads] == [True] * 4 + [False]
    # without a static stage it holds nothing back
    torch.manual_seed(0)
    model = _StandInRecordingHead()
    make_trainer(tmp_path / "c", standin_config(steps=2, transparency_static=True), model=model).fit()
    assert [torch.equal(h, model.heads[0]) for h in model.heads] == [True, False]

# ------------------------------------------------------------------ train.context_kl_warmup


class _StandInRecordingLossCfg(StandInModel):
    """The stand-in that records the context KL scale of every loss call."""

    def __init__(self):
        super().__init__()
        self.scales: list[float] = []

    def compute_loss(self, batch, loss_cfg, warmup: bool = False):
        self.scales.append(loss_cfg.ctx_kl_scale)
        return super().compute_loss(batch, loss_cfg, warmup)


def test_context_kl_warmup_ramps_the_scale_in_ten_stages(tmp_path):
    model = _StandInRecordingLossCfg()
    cfg = standin_config(steps=12, context_kl_warmup=10)
    cfg.loss.ctx_kl_scale = 0.5
    make_trainer(tmp_path / "a", cfg, model=model).fit()
    assert model.scales == pytest.approx([0.5 * k / 10 for k in range(10)] + [0.5, 0.5])
    assert cfg.loss.ctx_kl_scale == 0.5  # the run's config is not changed
    with pytest.raises(ConfigError, match="context_kl_warmup must be >= 0"):
        standin_config(context_kl_warmup=-1)


class _StandInRecordingStatic(StandInModel):
    """The stand-in that records n_static_frames and ctx_kl_scale of every loss call."""

    def __init__(self):
        super().__init__()
        self.seen: list[tuple[int, float]] = []

    def compute_loss(self, batch, loss_cfg, warmup: bool = False):
        self.seen.append((loss_cfg.n_static_frames, loss_cfg.ctx_kl_scale))
        return super().compute_loss(batch, loss_cfg, warmup)


def test_static_steps_give_every_frame_the_static_loss_first(tmp_path):
    model = _StandInRecordingStatic()
    cfg = standin_config(steps=6, static_steps=3, context_kl_warmup=5)
    horizon = cfg.model.world.horizon
    make_trainer(tmp_path / "a", cfg, model=model).fit()
    statics = [n for n, _ in model.seen]
    assert statics == [horizon + 1] * 3 + [cfg.loss.n_static_frames] * 3
    # the context KL warm-up still counts from the start of the run
    assert [s for _, s in model.seen] == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert cfg.loss.n_static_frames == 1  # the run's config is not changed
    with pytest.raises(ConfigError, match="static_steps must be >= 0"):
        standin_config(static_steps=-1)


def test_static_share_counts_the_stage_as_a_share_of_the_run_and_never_restarts(tmp_path):
    """train.static_share: the stage holds while the run's progress (steps here) is below the
    share; the step it ended at goes into the checkpoints, so that a resumed run with more
    steps (whose progress starts lower again) does not go back into it."""
    model = _StandInRecordingStatic()
    cfg = standin_config(steps=6, static_share=0.5)
    static_n = cfg.model.world.horizon + 1
    make_trainer(tmp_path / "a", cfg, model=model).fit()
    assert [n for n, _ in model.seen] == [static_n] * 3 + [1] * 3  # 0/6, 1/6, 2/6 < 0.5
    notes = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    ended = [r for r in notes if r.get("kind") == "note" and "static stage" in str(r)]
    assert len(ended) == 1 and "after 3 steps" in json.dumps(ended[0])
    model.seen.clear()
    make_trainer(tmp_path / "a", resume=True, model=model, steps=20).fit()  # 6/20 < 0.5
    assert [n for n, _ in model.seen] == [1] * 14
    with pytest.raises(ConfigError, match="static_share=1.0 must be in"):
        standin_config(static_share=1.0)


def test_static_share_follows_the_time_budget():
    """With train.max_minutes the share is one of the budget's time, whatever the steps."""
    from lpwm.train.recipe import StaticStage, run_progress

    cfg = standin_config(steps=10_000, static_share=0.25, max_minutes=2.0)
    stage = StaticStage(cfg.train)
    assert run_progress(cfg.train, 5, 60.0) == 0.5
    assert stage.may_be_on(0) and stage.at(5, 29.0) and stage.ended_at is None
    assert not stage.at(6, 31.0) and stage.ended_at == 6
    assert not stage.at(7, 0.0) and not stage.may_be_on(7)  # a new clock does not bring it back
    cfg.train.static_steps = 9
    assert stage.at(7, 0.0) and stage.may_be_on(8) and not stage.may_be_on(9)


def test_a_checkpoint_with_a_broken_static_end_names_the_field(tmp_path):
    from lpwm.train.checkpoint import CheckpointError, CheckpointManager

    make_trainer(tmp_path / "a", standin_config(steps=2, static_share=0.5)).fit()
    state = CheckpointManager(tmp_path / "a" / "checkpoints").path("last") / "state.json"
    meta = json.loads(state.read_text())
    assert meta["static_ended_at"] == 1
    for bad in ("3", -1, True):
        meta["static_ended_at"] = bad
        state.write_text(json.dumps(meta))
        with pytest.raises(CheckpointError, match="state.json: field 'static_ended_at'"):
            make_trainer(tmp_path / "a", resume=True, steps=4)


def test_static_loss_has_no_dynamics_or_context_terms():
    """n_static_frames = T + 1: every frame's static ELBO, no dynamics KL, no context KL."""
    from dataclasses import replace

    from lpwm.models import build_model
    from lpwm.presets import get_preset
    from lpwm.types import Batch

    torch.manual_seed(0)
    cfg = get_preset("tiny")
    model = build_model(cfg.model)
    frames = torch.randint(0, 255, (2, cfg.model.world.horizon + 1, 1, 32, 32, 3), dtype=torch.uint8)
    static = replace(cfg.loss, n_static_frames=cfg.model.world.horizon + 1)
    torch.manual_seed(1)
    loss, logs = model.compute_loss(Batch(frames=frames), static)
    assert logs["kl_dyn"] == 0.0 and logs["loss_kl_context"] == 0.0
    loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in model.dynamics.parameters())
    assert any(p.grad is not None and p.grad.any() for p in model.decoder.parameters())


@pytest.mark.parametrize("preset", ["tiny", "dvae-tiny"])
def test_static_dynamics_learn_on_detached_posteriors(preset):
    """loss.dyn_detached (train.static_dynamics): the static terms are those of n_s = T + 1
    exactly, the dynamics and context KLs run on every transition, and their gradient reaches
    the dynamics and context modules but not the encoder (particles, or the DVAE's patches)."""
    from dataclasses import replace

    from lpwm.models import build_model
    from lpwm.presets import get_preset
    from lpwm.types import Batch

    torch.manual_seed(0)
    cfg = get_preset(preset)
    model = build_model(cfg.model)
    frames = torch.randint(0, 255, (2, cfg.model.world.horizon + 1, 1, 32, 32, 3), dtype=torch.uint8)
    static = replace(cfg.loss, n_static_frames=cfg.model.world.horizon + 1)
    both = replace(static, dyn_detached=True)
    torch.manual_seed(1)
    loss_s, logs_s = model.compute_loss(Batch(frames=frames), static)
    torch.manual_seed(1)
    loss_b, logs_b = model.compute_loss(Batch(frames=frames), both)
    for k in ("kl", "loss_rec", "loss_obj_reg"):
        if k in logs_s:  # the DVAE has no transparency regulariser
            assert float(logs_s[k]) == float(logs_b[k]), k
    assert logs_b["kl_dyn"] > 0 and logs_b["loss_kl_context"] > 0
    # only the dynamics and context part of the loss, through its gradient
    model.zero_grad()
    (loss_b - loss_s).backward()
    assert any(p.grad is not None and p.grad.any() for p in model.dynamics.parameters())
    assert all(p.grad is None or not p.grad.any() for p in model.encoder.parameters())


def test_ctx_kl_scale_weights_only_the_context_kl():
    """loss = 0.1 * nu * (... + beta_dyn * (kl_dyn + ctx_kl_scale * kl_ctx) + ...)."""
    from dataclasses import replace

    from lpwm.models import build_model
    from lpwm.presets import get_preset
    from lpwm.types import Batch

    cfg = get_preset("tiny")
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    size, window = cfg.model.particles.image_size, cfg.model.world.horizon + 1
    batch = Batch(frames=torch.randint(0, 256, (2, window, 1, size, size, 3), dtype=torch.uint8))
    losses = {}
    for scale in (1.0, 0.0, 0.25):
        torch.manual_seed(1)
        with torch.no_grad():
            loss, logs = model.compute_loss(batch, replace(cfg.loss, ctx_kl_scale=scale))
        losses[scale] = (float(loss), float(logs["loss_kl_context"]))
    kl_ctx = losses[1.0][1]
    assert kl_ctx > 0 and all(v[1] == pytest.approx(kl_ctx) for v in losses.values())
    per_unit = losses[1.0][0] - losses[0.0][0]  # the context KL's share of the loss at scale 1
    assert per_unit > 0
    assert losses[0.25][0] == pytest.approx(losses[0.0][0] + 0.25 * per_unit, rel=1e-5)


@pytest.mark.parametrize("transp_grad", [True, False])
def test_dyn_kl_transp_grad_decides_whether_the_dynamics_kl_pushes_transparency(transp_grad):
    """loss.dyn_kl_transp_grad: the dynamics KL of position, scale, depth and features is
    weighted by z_t either way (same loss); only with True does that weight pass a gradient to
    z_t. With the static KLs and the regulariser off, that weight is the only way from the
    loss to z_t (the rendering was computed before z_t became a leaf here)."""
    from dataclasses import replace

    from lpwm.models import build_model
    from lpwm.objective import elbo
    from lpwm.presets import get_preset

    cfg = get_preset("tiny")
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    x = torch.rand(2, cfg.model.world.horizon + 1, 3, 32, 32)
    with torch.no_grad():
        out = model(x, deterministic=True)
    z = out.post.z_transp.clone().requires_grad_(True)
    out.post = replace(out.post, z_transp=z)
    lcfg = replace(cfg.loss, beta_kl=0.0, beta_obj=0.0, dyn_kl_transp_grad=transp_grad)
    loss, logs = elbo(out, x, cfg.model.particles, lcfg)
    reference, _ = elbo(out, x, cfg.model.particles, replace(lcfg, dyn_kl_transp_grad=True))
    assert float(loss.detach()) == float(reference.detach()) and float(logs["kl_dyn"]) > 0
    (grad,) = torch.autograd.grad(loss, z, allow_unused=True)
    if transp_grad:
        assert grad is not None and grad.abs().sum() > 0
        # a particle's gradient is beta_dyn times its own dynamics KL (times the loss's scale):
        # never negative, so gradient descent can only lower z_t for it
        assert (grad[:, 1:] >= 0).all() and not grad[:, 0].any()
    else:
        assert grad is None or not grad.any()


class _StandInRecordingAutocast(StandInModel):
    """The stand-in that records, per loss call, whether bf16 autocast was on."""

    def __init__(self):
        super().__init__()
        self.autocast: list[bool] = []

    def compute_loss(self, batch, loss_cfg, warmup: bool = False):
        on = torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
        self.autocast.append(on)
        return super().compute_loss(batch, loss_cfg, warmup)


@pytest.mark.parametrize("native", [True, False])
def test_fast_mode_runs_bf16_only_where_native_and_bf16_forces_it(tmp_path, native, monkeypatch):
    import lpwm.perf as perf
    monkeypatch.setattr(perf, "cpu_flags", lambda: frozenset({"amx_bf16"} if native else {"avx2"}))
    for name, train in (("fast", dict(fast=True)), ("bf16", dict(bf16=True)), ("fp32", {})):
        model = _StandInRecordingAutocast()
        trainer = make_trainer(tmp_path / name, standin_config(steps=2, **train), model=model)
        trainer.fit()
        expected = name == "bf16" or (name == "fast" and native)
        assert model.autocast and all(on == expected for on in model.autocast), name
        notes = [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").open()]
        emulated = [n for n in notes if "no native bf16" in json.dumps(n)]
        assert bool(emulated) == (not native and name != "fp32"), name


@pytest.mark.parametrize("retain", [True, False])
def test_cpu_trainer_keeps_freed_memory_unless_told_not_to(tmp_path, retain, monkeypatch):
    import lpwm.train.trainer as trainer_mod
    calls = []
    monkeypatch.setattr(trainer_mod, "retain_freed_memory", lambda on=True: calls.append(on))
    make_trainer(tmp_path / "run", standin_config(steps=1, retain_freed_memory=retain))
    assert calls == ([True] if retain else [])


def test_compiled_loss_trains_like_the_eager_one(tmp_path, monkeypatch):
    """train.compile wraps the loss in torch.compile (here with the aot_eager backend: dynamo's
    trace and AOT autograd without inductor's C++ build) and trains to the eager weights."""
    compiled = []
    real_compile = torch.compile

    def compile_aot_eager(fn, **kwargs):
        compiled.append(fn)
        return real_compile(fn, backend="aot_eager", **kwargs)

    weights = {}
    for name, on in (("eager", False), ("compiled", True)):
        monkeypatch.setattr(torch, "compile", compile_aot_eager)
        trainer = make_trainer(tmp_path / name, standin_config(steps=3, compile=on))
        trainer.fit()
        monkeypatch.undo()
        weights[name] = {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}
    assert len(compiled) == 1
    torch.manual_seed(0)
    init = StandInModel().state_dict()  # make_trainer's initial weights
    assert not torch.equal(weights["compiled"]["enc.weight"], init["enc.weight"])
    for k, v in weights["eager"].items():
        torch.testing.assert_close(weights["compiled"][k], v, rtol=1e-5, atol=1e-6, msg=k)


@pytest.mark.parametrize("train,mode", [({}, "lean"), ({"fast": True}, "keep"),
                                        ({"fast": True, "cnn_memory": "recompute"}, "recompute"),
                                        ({"cnn_memory": "keep"}, "keep")])
def test_cnn_memory_mode_of_a_run(tmp_path, train, mode):
    from lpwm.models import build_model
    from lpwm.nn.cnn import CNNDecoder, CNNEncoder
    from lpwm.particles.spatial import set_cnn_memory
    from lpwm.presets import get_preset
    cfg = standin_config(steps=1, **train)
    model = build_model(get_preset("tiny").model)
    set_cnn_memory(model, "keep" if mode != "keep" else "lean")  # the trainer must change it
    make_trainer(tmp_path / "run", cfg, model=model)
    stacks = [m for m in model.modules() if isinstance(m, (CNNEncoder, CNNDecoder))]
    assert stacks and all(m.memory == mode for m in stacks)
    with pytest.raises(ConfigError, match="cnn_memory"):
        standin_config(cnn_memory="none")


def _record_lrs(trainer) -> list[float]:
    """The learning rate of every optimizer step the trainer takes from now on."""
    seen: list[float] = []
    step = trainer.optimizer.step

    def recording_step(*args, **kwargs):
        seen.append(trainer.optimizer.param_groups[0]["lr"])
        return step(*args, **kwargs)

    trainer.optimizer.step = recording_step
    return seen


def test_lr_decay_falls_linearly_to_zero_over_the_last_fraction(tmp_path):
    cfg = standin_config(steps=10, lr_decay=0.4)
    trainer = make_trainer(tmp_path / "a", cfg)
    seen = _record_lrs(trainer)
    trainer.fit()
    # constant for steps 0..5, then (10 - s) / 4 of train.lr: 1, 0.75, 0.5, 0.25
    assert seen == pytest.approx([1e-2] * 7 + [0.75e-2, 0.5e-2, 0.25e-2])
    # a resumed run to 16 steps: the schedule follows the new length (from step 10 the factor
    # is min(1, (16 - s) / 6.4) = 1 until s = 9.6), and no note says that train.lr changed
    resumed = make_trainer(tmp_path / "a", resume=True, steps=16)
    seen = _record_lrs(resumed)
    resumed.fit()
    assert seen == pytest.approx([1e-2 * min(1.0, (16 - s) / 6.4) for s in range(10, 16)])
    notes = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert not [n for n in notes if n.get("kind") == "note" and "train.lr" in str(n)]
    with pytest.raises(ConfigError, match="lr_decay=1.5 must be in"):
        standin_config(lr_decay=1.5)


def test_lr_decay_with_a_time_budget_follows_the_clock():
    from lpwm.train.recipe import lr_factor

    tc = standin_config(steps=1000, lr_decay=0.5, max_minutes=10).train
    assert lr_factor(tc, 0, 0.0) == 1.0
    assert lr_factor(tc, 10, 300.0) == 1.0  # half the time: the decay starts
    assert lr_factor(tc, 20, 450.0) == pytest.approx(0.5)  # the clock is further than the steps
    assert lr_factor(tc, 900, 60.0) == pytest.approx(0.2)  # the steps are further than the clock
    assert lr_factor(tc, 20, 700.0) == 0.0
    tc.lr_decay = 0.0
    assert lr_factor(tc, 999, 599.0) == 1.0


def test_static_background_renders_each_clip_on_its_mean_background(tmp_path):
    """train.static_background: only static-stage steps set loss.bg_clip_mean, and with it every
    frame of a clip is drawn on the decoded mean of the clip's background latents while the
    particles are each frame's own."""
    from dataclasses import replace

    from lpwm.config import apply_overrides
    from lpwm.models import build_model
    from lpwm.presets import get_preset
    from lpwm.train.recipe import loss_config_at

    cfg = apply_overrides(get_preset("tiny"), ["train.steps=10", "train.static_background=true"])
    assert [loss_config_at(cfg, 0, s).bg_clip_mean for s in (True, False)] == [True, False]
    plain = apply_overrides(get_preset("tiny"), ["train.steps=10"])
    assert not loss_config_at(plain, 0, True).bg_clip_mean
    with pytest.raises(ConfigError, match="static_background .*model.kind='dvae'"):
        apply_overrides(get_preset("dvae-tiny"), ["train.static_background=true"]).validate()

    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    x = torch.rand(2, cfg.model.world.horizon + 1, 3, 32, 32, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        own = model(x, deterministic=True)
        mean = model(x, deterministic=True, clip_background=True)
        post = own.post.state
        expect = model.decode_selected(replace(post, bg=post.bg.mean(1, keepdim=True).expand_as(post.bg)),
                                       own.post.render_idx)
    assert torch.allclose(mean.render.bg, expect.bg) and torch.allclose(mean.rec, expect.rec)
    first = mean.render.bg[:, :1].expand_as(mean.render.bg)
    assert torch.allclose(mean.render.bg, first, atol=1e-6)  # one background per clip
    assert not torch.allclose(own.render.bg, first, atol=1e-3)  # which the frames' own are not
    assert torch.equal(mean.render.glimpses, own.render.glimpses)
    # a clip of one repeated frame: its mean background is the frame's own
    still = x[:, :1].expand_as(x).contiguous()
    with torch.no_grad():
        a, b = model(still, deterministic=True), model(still, deterministic=True, clip_background=True)
    assert torch.allclose(a.rec, b.rec, atol=1e-5)
