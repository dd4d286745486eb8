"""The lean CNN backward (lpwm.nn.lean_cnn): the same outputs and bit-identical gradients as
plain autograd for every plain stack of the model, less memory kept, and the fallbacks."""
import pytest
import torch

from lpwm.nn.cnn import CNNDecoder, CNNEncoder
from lpwm.nn.lean_cnn import lean_forward, lean_plan
from lpwm.particles.spatial import set_cnn_memory


def _grads(stack, x, g, lean):
    stack.zero_grad()
    x = x.detach().clone().requires_grad_(True)
    y = lean_forward(stack, x) if lean else stack(x)
    y.backward(g)
    return y.detach(), x.grad, {n: p.grad.clone() for n, p in stack.named_parameters()}


@pytest.mark.parametrize("make,shape", [
    (lambda: CNNEncoder(3, 8, (1, 2), 1, pad_mode="replicate"), (5, 3, 8, 8)),  # proposals
    (lambda: CNNEncoder(3, 8, (1, 2, 2), 8), (5, 3, 16, 16)),  # glimpse encoder, zeros
    (lambda: CNNEncoder(3, 8, (1, 2), 4, mid_blocks=True, num_res_blocks=2), (3, 3, 8, 8)),
    (lambda: CNNDecoder(4, 8, (1, 2, 2), 4), (5, 4, 4, 4)),  # glimpse decoder, replicate
    (lambda: CNNDecoder(4, 8, (1, 2), 3, pad_mode="zeros", mid_blocks=True), (3, 4, 4, 4)),
])
@pytest.mark.parametrize("layout", ["nchw", "channels_last"])
def test_lean_equals_autograd_bit_for_bit(make, shape, layout):
    torch.manual_seed(0)
    stack = make()
    x = torch.randn(shape)
    if layout == "channels_last":
        x = x.contiguous(memory_format=torch.channels_last)
    g = torch.randn_like(stack(x))
    y0, gx0, gp0 = _grads(stack, x, g, lean=False)
    y1, gx1, gp1 = _grads(stack, x, g, lean=True)
    assert torch.equal(y0, y1)
    assert torch.equal(gx0, gx1)
    for name in gp0:
        assert torch.equal(gp0[name], gp1[name]), name


def test_lean_keeps_less_for_backward():
    torch.manual_seed(0)
    stack = CNNEncoder(3, 8, (1, 2, 2), 8)
    x = torch.randn(16, 3, 16, 16, requires_grad=True)

    def saved_bytes(fn):
        seen = {}

        def pack(t):
            seen[t.untyped_storage().data_ptr()] = t.untyped_storage().nbytes()
            return t
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            fn()
        return sum(seen.values())
    plain = saved_bytes(lambda: stack(x))
    lean = saved_bytes(lambda: lean_forward(stack, x))
    assert lean < 0.5 * plain, (lean, plain)


def test_residual_and_reflect_stacks_are_not_lean():
    assert lean_plan(CNNEncoder(3, 8, (1, 2), 4, residual=True)) is None
    assert lean_plan(CNNEncoder(3, 8, (1, 2), 4, pad_mode="reflect")) is None
    assert lean_forward(CNNDecoder(4, 8, (1, 2), 3, residual=True), torch.randn(1, 4, 4, 4)) is None


def test_model_training_step_is_identical_in_every_memory_mode():
    from lpwm.models import build_model
    from lpwm.presets import get_preset
    from lpwm.types import Batch
    cfg = get_preset("tiny")
    s, t = cfg.model.particles.image_size, cfg.model.world.horizon
    torch.manual_seed(0)
    model = build_model(cfg.model).train()
    frames = torch.randint(0, 256, (2, t + 1, 1, s, s, 3), dtype=torch.uint8)
    runs = {}
    for mode in ("keep", "lean", "recompute"):
        assert set_cnn_memory(model, mode) == 7
        model.zero_grad()
        torch.manual_seed(1)
        loss, _ = model.compute_loss(Batch(frames=frames), cfg.loss)
        loss.backward()
        runs[mode] = (loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters()
                                      if p.grad is not None})
    for mode in ("lean", "recompute"):
        assert torch.equal(runs[mode][0], runs["keep"][0])
        for name, g in runs["keep"][1].items():
            assert torch.equal(g, runs[mode][1][name]), (mode, name)
    with pytest.raises(ValueError, match="memory mode"):
        set_cnn_memory(model, "some")
