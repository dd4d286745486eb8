"""lpwm.train.resume: starting weights, the optimizer's settings on resume, and the weight
health that decides which checkpoints are good (the resume itself: tests/test_train.py)."""
from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from lpwm.config import TrainConfig
from lpwm.train.checkpoint import CheckpointError
from lpwm.train.resume import (
    GOOD_MAX_GROWTH,
    GOOD_RMS_GROWTH,
    WeightGuard,
    apply_hyperparameters,
    init_weights,
    weights_health,
)


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2))


def test_weights_health_is_the_rms_and_largest_magnitude_of_trainable_weights():
    net = _net()
    net[1].weight.requires_grad_(False)
    net[1].weight.data.fill_(1e3)  # frozen: not counted
    flat = torch.cat([p.detach().flatten() for p in net.parameters() if p.requires_grad])
    h = weights_health(net)
    assert h["finite"] == 1.0
    assert h["rms"] == pytest.approx(float(flat.pow(2).mean().sqrt()), rel=1e-6)
    assert h["max_abs"] == pytest.approx(float(flat.abs().max()), rel=1e-6)


def test_weight_guard_keeps_steady_weights_and_rejects_sudden_growth_or_nan():
    net = _net()
    guard = WeightGuard(net)
    start = dict(guard.ref)
    good, record = guard.judge()
    assert good and record["good"] and record["weights"] == start
    with torch.no_grad():  # grown, but within both factors: good, and the new reference
        for p in net.parameters():
            p.mul_(2.0)
    good, _ = guard.judge()
    assert good and guard.ref["rms"] == pytest.approx(2 * start["rms"], rel=1e-6)
    kept = dict(guard.ref)
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(GOOD_RMS_GROWTH * 1.5)
    good, record = guard.judge()
    assert not good and not record["good"] and guard.ref == kept  # the reference stays
    with torch.no_grad():
        for p in net.parameters():
            p.div_(GOOD_RMS_GROWTH * 1.5)
        net[0].weight[0, 0] = float("nan")
    good, record = guard.judge()
    assert not good and record["weights"]["finite"] == 0.0 and guard.ref == kept
    assert GOOD_MAX_GROWTH > GOOD_RMS_GROWTH  # one large weight alone is judged more leniently


def test_weight_guard_starts_from_a_resumed_reference():
    net = _net()
    ref = {"rms": weights_health(net)["rms"] / (2 * GOOD_RMS_GROWTH), "max_abs": 1.0, "finite": 1.0}
    good, _ = WeightGuard(net, ref).judge()
    assert not good  # grown more than the factor since the checkpoint's reference


def test_apply_hyperparameters_sets_the_config_and_notes_what_changed():
    net = _net()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, betas=(0.9, 0.999), eps=1e-8)
    for g in opt.param_groups:
        g["lr"], g["base_lr"] = 2e-4, 1e-3  # mid-decay: the base rate is what counts
    notes: list[str] = []
    apply_hyperparameters(opt, TrainConfig(lr=1e-3, adam_betas=(0.9, 0.999), adam_eps=1e-8,
                                           weight_decay=0.0), notes)
    assert notes == []
    apply_hyperparameters(opt, TrainConfig(lr=5e-4, adam_betas=(0.5, 0.9), adam_eps=1e-8,
                                           weight_decay=0.0), notes)
    assert len(notes) == 2
    assert "train.lr is now 0.0005" in notes[0] and "0.001" in notes[0]
    assert "train.adam_betas is now [0.5, 0.9]" in notes[1] and "[0.9, 0.999]" in notes[1]
    assert all(g["lr"] == 5e-4 and g["betas"] == (0.5, 0.9) for g in opt.param_groups)


def test_init_weights_loads_a_matching_file_and_names_the_keys_that_do_not_fit(tmp_path):
    src, dst = _net(), nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2))
    path = tmp_path / "model.safetensors"
    save_file({k: v.contiguous() for k, v in src.state_dict().items()}, str(path))
    notes: list[str] = []
    init_weights(dst, str(path), notes)
    assert all(torch.equal(a, b) for a, b in zip(src.state_dict().values(),
                                                 dst.state_dict().values(), strict=True))
    assert notes == [f"initial weights from {path}"]
    other = nn.Sequential(nn.Linear(3, 5), nn.Linear(5, 2), nn.Linear(2, 2))
    with pytest.raises(CheckpointError) as e:
        init_weights(other, str(path), notes)
    msg = str(e.value)
    assert "2 missing: 2.bias, 2.weight" in msg
    assert "of another shape" in msg and "0.weight" in msg
