"""Lean backward for the plain CNN stacks of `lpwm.nn.cnn`: the same forward, a third of the
memory kept for backward (docs/performance.md, "Memory").

A plain stack (conv3x3 -> GroupNorm -> GELU blocks, the paper's configurations) is a chain of
convolutions, each fed by the previous one's output through GroupNorm, GELU, a resampling (the
encoder's asymmetric zero pad before a stride-2 conv, the decoder's nearest x2 upsampling) and
the convolution's own padding (zeros, or replicate copies). Autograd keeps, for every block, the
convolution's output (GroupNorm's input), GroupNorm's output (GELU's input) and the padded
GELU output (the next convolution's input). `NormActConv` fuses one link of the chain,

    b -> GroupNorm -> GELU -> resample -> pad -> conv,

and keeps only b (with GroupNorm's per-group mean and 1/std). Its backward recomputes the
element-wise part from b (the same kernels on the same input: the same values) and then runs
the backward kernels autograd would run, in the same order, so losses and gradients are
bit-identical (tests/test_lean_cnn.py). The price is one more pass of the element-wise part of
the CNNs in backward; the convolutions are not recomputed (unlike `torch.utils.checkpoint`,
`lpwm.particles.spatial.set_cnn_recompute`).

`lean_forward(stack, x)` runs a `CNNEncoder` or `CNNDecoder` that way; stacks with residual
blocks return None (the caller runs them as usual).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class LinkSpec:
    """The static part of one link: GroupNorm groups and eps; resample "none", "pad01" /
    "pad01_replicate" (pad right and bottom by one with zeros / copies, before a stride-2
    conv) or "up2" (nearest x2); the conv's `ConvSpec`."""

    groups: int
    eps: float
    resample: str  # "none", "pad01", "pad01_replicate" or "up2"
    conv: ConvSpec


@dataclass(frozen=True)
class ConvSpec:
    """A conv's stride, padding and padding mode ("zeros" or "replicate")."""

    stride: int
    padding: int
    pad_mode: str


def _conv(x: torch.Tensor, w: torch.Tensor, bias: Optional[torch.Tensor], cs: ConvSpec):
    """(conv output, the conv kernel's input): replicate padding is an explicit copy, as
    `nn.Conv2d` does it."""
    if cs.pad_mode == "replicate" and cs.padding:
        xp = F.pad(x, (cs.padding,) * 4, mode="replicate")
        return F.conv2d(xp, w, bias, cs.stride, 0), xp
    return F.conv2d(x, w, bias, cs.stride, cs.padding), x


def _conv_backward(grad_out, x, xp, w, has_bias: bool, cs: ConvSpec, input_grad: bool = True):
    """Gradients (input, weight, bias) of `_conv` with autograd's kernels; xp is the kernel's
    input `_conv` returned (x itself unless replicate-padded)."""
    conv_pad = 0 if xp is not x else cs.padding
    g, g_w, g_b = torch.ops.aten.convolution_backward(
        grad_out, xp, w, [w.shape[0]] if has_bias else None, [cs.stride] * 2, [conv_pad] * 2,
        [1, 1], False, [0, 0], 1, [input_grad, True, has_bias])
    if input_grad and xp is not x:
        g = torch.ops.aten.replication_pad2d_backward(g, x, [cs.padding] * 4)
    return g, g_w, g_b


def _elementwise(b, gn_w, gn_b, spec: LinkSpec):
    """b [N, C, H, W] -> (GroupNorm output, its mean, rstd, GELU output, resampled)."""
    n, c = b.shape[:2]
    hw = b.shape[2] * b.shape[3]
    normed, mean, rstd = torch.native_group_norm(b, gn_w, gn_b, n, c, hw, spec.groups, spec.eps)
    act = F.gelu(normed)
    if spec.resample == "pad01":
        res = F.pad(act, (0, 1, 0, 1))
    elif spec.resample == "pad01_replicate":
        res = F.pad(act, (0, 1, 0, 1), mode="replicate")
    elif spec.resample == "up2":
        res = F.interpolate(act, scale_factor=2.0, mode="nearest")
    else:
        res = act
    return normed, mean, rstd, act, res


class NormActConv(torch.autograd.Function):
    """conv(resample(GELU(GroupNorm(b)))) keeping only b, mean and rstd for backward."""

    @staticmethod
    def forward(ctx, b, gn_w, gn_b, conv_w, conv_b, spec: LinkSpec):  # type: ignore[override]
        _, mean, rstd, _, res = _elementwise(b, gn_w, gn_b, spec)
        out, _ = _conv(res, conv_w, conv_b, spec.conv)
        ctx.save_for_backward(b, mean, rstd, gn_w, gn_b, conv_w)
        ctx.spec, ctx.has_bias = spec, conv_b is not None
        return out

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        b, mean, rstd, gn_w, gn_b, conv_w = ctx.saved_tensors
        spec: LinkSpec = ctx.spec
        n, c, h, w = b.shape
        with torch.no_grad():  # each temporary goes right after its last use
            normed, _, _, act, res = _elementwise(b, gn_w, gn_b, spec)
            _, xp = _conv(res, conv_w, None, spec.conv) if spec.conv.pad_mode == "replicate" \
                else (None, res)
            g, g_w, g_bias = _conv_backward(grad_out, res, xp, conv_w, ctx.has_bias, spec.conv)
            del xp
            if spec.resample == "pad01":
                g = g[:, :, :h, :w]
            elif spec.resample == "pad01_replicate":
                g = torch.ops.aten.replication_pad2d_backward(g, act, [0, 1, 0, 1])
            elif spec.resample == "up2":
                g = torch.ops.aten.upsample_nearest2d_backward(g, list(res.shape[2:]),
                                                               [n, c, h, w], 2.0, 2.0)
            del res, act
            g = torch.ops.aten.gelu_backward(g, normed)
            del normed
            g_b, g_gnw, g_gnb = torch.ops.aten.native_group_norm_backward(
                g, b, mean, rstd, gn_w, n, c, h * w, spec.groups, [True, True, True])
        return g_b, g_gnw, g_gnb, g_w, g_bias if ctx.has_bias else None, None


class ConvConv(torch.autograd.Function):
    """conv2(conv1(x)) keeping only x: the first conv (a stack's `conv_in`, from the image's
    few channels, or from a latent map) runs again in backward, which is cheap, instead of
    its output being kept."""

    @staticmethod
    def forward(ctx, x, w1, b1, w2, b2, specs):  # type: ignore[override]
        cs1, cs2 = specs
        h, _ = _conv(x, w1, b1, cs1)
        out, _ = _conv(h, w2, b2, cs2)
        ctx.save_for_backward(x, w1, b1, w2)
        ctx.specs, ctx.has_bias = specs, (b1 is not None, b2 is not None)
        return out

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        x, w1, b1, w2 = ctx.saved_tensors
        cs1, cs2 = ctx.specs
        hb1, hb2 = ctx.has_bias
        with torch.no_grad():
            h, xp = _conv(x, w1, b1, cs1)
            hp = _conv(h, w2, None, cs2)[1] if cs2.pad_mode == "replicate" else h
            g_h, g_w2, g_b2 = _conv_backward(grad_out, h, hp, w2, hb2, cs2)
            del h, hp
            g_x, g_w1, g_b1 = _conv_backward(g_h, x, xp, w1, hb1, cs1, ctx.needs_input_grad[0])
        return g_x, g_w1, g_b1 if hb1 else None, g_w2, g_b2 if hb2 else None, None


def _conv_spec(conv: nn.Conv2d) -> Optional[ConvSpec]:
    """The `ConvSpec` of a square conv with zeros or replicate padding, else None."""
    if conv.padding[0] != conv.padding[1] or conv.stride[0] != conv.stride[1] \
            or conv.dilation != (1, 1) or conv.groups != 1:
        return None
    if conv.padding[0] and conv.padding_mode not in ("zeros", "replicate"):
        return None
    return ConvSpec(conv.stride[0], conv.padding[0], conv.padding_mode if conv.padding[0] else "zeros")


def _chain(stack: nn.Module) -> Optional[list[tuple[str, nn.Module]]]:
    """The stack's operations in order, as ("conv", Conv2d), ("norm", GroupNorm),
    ("pad01", None), ("pad01_replicate", None) and ("up2", None); None for residual stacks."""
    from lpwm.nn.cnn import CNNDecoder, CNNEncoder, ConvBlock, Downsample, Upsample
    ops: list[tuple[str, Optional[nn.Module]]] = []

    def blocks(mods) -> bool:
        for blk in mods:
            if not isinstance(blk, ConvBlock):
                return False
            ops.extend([("conv", blk.conv), ("norm", blk.norm)])
        return True

    def middle() -> bool:
        return stack.mid is None or blocks([stack.mid.block_1, stack.mid.block_2])

    if not isinstance(stack, (CNNEncoder, CNNDecoder)) or stack.norm_out is not None:
        return None
    ops.append(("conv", stack.conv_in))
    if isinstance(stack, CNNEncoder):
        for level in stack.down:
            if not blocks(level.block):
                return None
            down = getattr(level, "downsample", None)
            if isinstance(down, Downsample):
                if down.mode not in ("constant", "replicate"):
                    return None
                ops.extend([("pad01" if down.mode == "constant" else "pad01_replicate", None),
                            ("conv", down.conv)])
        if not middle():
            return None
    else:
        if not middle():
            return None
        for level in reversed(stack.up):
            if not blocks(level.block):
                return None
            up = getattr(level, "upsample", None)
            if isinstance(up, Upsample):
                ops.extend([("up2", None), ("conv", up.conv)])
    ops.append(("conv", stack.conv_out))
    if any(kind == "conv" and _conv_spec(m) is None for kind, m in ops):
        return None
    return ops


Step = tuple[str, tuple]
Plan = list[Step]


def lean_plan(stack: nn.Module) -> Optional[Plan]:
    """The stack as steps: ("link", (norm, conv, LinkSpec)) where a GroupNorm comes first,
    ("conv", (conv,)) for a conv on the previous conv's output, and ("conv2", (conv1, conv2,
    specs)) for `conv_in` and the conv after it. None when the stack cannot run lean (residual
    blocks, reflect or circular padding)."""
    ops = _chain(stack)
    if ops is None:
        return None
    plan: Plan = []
    i = 0
    while i < len(ops):
        kind, mod = ops[i]
        if kind == "conv":
            plan.append(("conv", (mod,)))
            i += 1
            continue
        resample = "none"
        if ops[i + 1][0] != "conv":
            resample = ops[i + 1][0]
            i += 1
        conv = ops[i + 1][1]
        spec = LinkSpec(mod.num_groups, mod.eps, resample, _conv_spec(conv))  # type: ignore
        plan.append(("link", (mod, conv, spec)))
        i += 2
    if len(plan) > 1 and plan[0][0] == plan[1][0] == "conv":
        c1, c2 = plan[0][1][0], plan[1][1][0]
        plan[:2] = [("conv2", (c1, c2, (_conv_spec(c1), _conv_spec(c2))))]
    return plan


def lean_forward(stack: nn.Module, x: torch.Tensor) -> Optional[torch.Tensor]:
    """stack(x) for a plain `CNNEncoder` / `CNNDecoder` with the lean backward (module
    docstring); None when the stack cannot run so (`lean_plan`). Only worth it while autograd
    records: without gradients the plain forward keeps nothing anyway."""
    plan = lean_plan(stack)  # a few dozen isinstance checks: cheaper than a stale cache
    if plan is None:
        return None
    h = x
    for kind, args in plan:
        if kind == "conv":
            h = args[0](h)
        elif kind == "conv2":
            c1, c2, specs = args
            h = ConvConv.apply(h, c1.weight, c1.bias, c2.weight, c2.bias, specs)
        else:
            norm, conv, spec = args
            h = NormActConv.apply(h, norm.weight, norm.bias, conv.weight, conv.bias, spec)
    return h
