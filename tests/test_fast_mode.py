"""Fast mode (bf16 autocast, `TrainConfig.bf16`) against the reference fixtures, at a looser
tolerance than float32 parity (docs/performance.md, "Fast mode"):

- the discrete choices are the float32 ones: the top-L filter (enc_idx / render_idx) and the
  background mask (the proposals and the attribute encoder stay in float32);
- every continuous forward output of the particle encoder and decoder within
  |fast - ref| <= 2e-2 + 2e-2 |ref|; context and dynamics (bf16 transformers) within 4e-2;
- the total loss within 1e-2 relative, every loss term within 5e-2 relative (or 5e-2 absolute
  for terms near zero);
- a training step runs and gives finite float32 gradients.

Also the memory option (CNN activations recomputed in backward): bit-identical gradients.
"""
import pytest
import torch

from lpwm.reference.fixtures import reference_case_dir

TOL_PARTICLES = 2e-2
TOL_WORLD = 4e-2


def _case(name):
    from lpwm.reference.fixtures import load_case
    return load_case(reference_case_dir(name))


def _fast_forward(case):
    from lpwm.reference.check import _cond, build_from_case
    torch.manual_seed(0)
    model = build_from_case(case)
    x = case.inp("x")
    if x.dim() == 4:
        x = x[:, None]
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(x, deterministic=True, **_cond(case))
    return model, x, out


@pytest.mark.parametrize("bf16_cnns", [True, False])
@pytest.mark.parametrize("name", ["dlp", "lpwm"])
def test_fast_forward_matches_reference(name, bf16_cnns, monkeypatch):
    import lpwm.particles.spatial as spatial
    from lpwm.reference.check import _forward_map
    monkeypatch.setattr(spatial, "CPU_BF16_CNNS", bf16_cnns)
    case = _case(name)
    _, x, out = _fast_forward(case)
    checked = 0
    for key, ours in _forward_map(out).items():
        if key not in case.outputs:
            continue
        ref = case.out(key)
        ours = ours.detach()
        if ours.numel() != ref.numel():  # goal cases record the goal frame last
            ref = ref[:, :x.shape[1]]
        ours = ours.reshape(ref.shape)
        if "idx" in key or key == "post/bg_enc_mask":
            assert torch.equal(ours.to(ref.dtype), ref), f"{name}: {key} differs in fast mode"
            continue
        assert ours.dtype == torch.float32 or key.startswith(("ctx/", "dyn/")), key
        tol = TOL_WORLD if key.startswith(("ctx/", "dyn/")) else TOL_PARTICLES
        err = ((ours.double() - ref.double()).abs() / (tol + tol * ref.double().abs())).max()
        assert err <= 1, f"{name}: {key} beyond the fast-mode tolerance ({float(err):.2f} x tol)"
        checked += 1
    assert checked > 20


@pytest.mark.parametrize("name", ["dlp", "lpwm"])
def test_fast_losses_match_reference(name):
    from lpwm.objective import elbo
    from lpwm.reference.check import _loss_cfg
    case = _case(name)
    model, x, out = _fast_forward(case)
    _, logs = elbo(out, x, model.cfg.particles, _loss_cfg(case))
    for k, v in logs.items():
        key = f"loss/normal/{k}"
        if key not in case.outputs:
            continue
        ref = float(case.outputs[key])
        diff = abs(float(v) - ref)
        tol = 1e-2 * abs(ref) if k == "loss" else max(5e-2 * abs(ref), 5e-2)
        assert diff <= tol, f"{name}: {k} = {float(v)} vs reference {ref} in fast mode"


def test_fast_training_step_has_finite_float32_grads():
    from lpwm.models import build_model
    from lpwm.presets import get_preset
    from lpwm.types import Batch
    cfg = get_preset("tiny-v1")
    cfg.model.particles.image_size = 32
    cfg.model.particles.n_particles = 16
    cfg.model.particles.n_render = 4
    cfg.model.particles.mlp_hidden_dim = 32
    torch.manual_seed(0)
    model = build_model(cfg.model).train()
    t = cfg.model.world.horizon
    frames = torch.randint(0, 256, (2, t + 1, 1, 32, 32, 3), dtype=torch.uint8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, logs = model.compute_loss(Batch(frames=frames), cfg.loss)
    loss.backward()
    assert torch.isfinite(loss)
    for n, p in model.named_parameters():
        assert p.grad is None or (p.grad.dtype == torch.float32 and torch.isfinite(p.grad).all()), n


def test_cnn_recompute_gives_identical_gradients():
    """The memory option (particles/spatial.py `set_cnn_recompute`): CNN activations recomputed
    in backward give bit-identical losses and gradients."""
    from lpwm.models import build_model
    from lpwm.particles.spatial import set_cnn_recompute
    from lpwm.presets import get_preset
    from lpwm.types import Batch
    cfg = get_preset("tiny-v1")
    s, t = cfg.model.particles.image_size, cfg.model.world.horizon
    torch.manual_seed(0)
    model = build_model(cfg.model).train()
    frames = torch.randint(0, 256, (2, t + 1, 1, s, s, 3), dtype=torch.uint8)
    runs = []
    for on in (False, True):
        assert set_cnn_recompute(model, on) == 7
        model.zero_grad()
        torch.manual_seed(1)
        loss, _ = model.compute_loss(Batch(frames=frames), cfg.loss)
        loss.backward()
        runs.append((loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters()
                                     if p.grad is not None}))
    assert torch.equal(runs[0][0], runs[1][0])
    for name, g in runs[0][1].items():
        assert torch.equal(g, runs[1][1][name]), name
