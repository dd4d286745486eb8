"""Which particles an encoded frame renders (paper Sec. 3, "particle filtering"): the L of M
with the smallest filtering score V(z) (the keypoint's and the offset's variance), and, as an
lpwm option (`model.particles.render_nms`, off in the reference), the same choice with
non-maximum suppression, so that the L slots do not go to several proposals of one object.

Why the option: at 32x32 with 4x4 proposal patches an object of 5-8 px spans several patches,
and their proposals are all certain. In a `tiny` model trained 710 steps on the sprites world,
47% of the 12 rendered particles sat within 2 px of another rendered one, while 13% of the
sprites had a proposal within 3 px that was not rendered (so no particle could find them).
Measured with a radius of 3 px (docs/training.md, "Time to quality"), it did not help: the
sprites' particles all switched off after the static stage; more rendered particles
(`n_render`) gave the slots to more objects instead.

`model.particles.render_by="transparency"` (also off in the reference) passes the negated mean
z_t as the score, so that an encoded frame renders its L most opaque particles as a generated
one does; measured on top of the identity start with a coarse background colour path, physics2d
found 90% of its objects against 86%, and every sprite particle switched off by step 160.
"""
from __future__ import annotations

import torch


def render_selection(v: torch.Tensor, pos: torch.Tensor, n_render: int,
                     radius: float = 0.0) -> torch.Tensor:
    """Indices [N, L] (L = `n_render`) of the particles to render, from the filtering scores
    v [N, M] and the particles' positions pos [N, M, 2] (in [-1, 1]).

    radius <= 0: the L smallest scores in ascending order (torch.topk; the reference).
    radius > 0 (in the positions' units): greedy suppression in ascending order of v: a
    particle within `radius` of one already chosen waits until no particle outside every
    chosen one's radius is left, and then the smallest scores of those that waited fill the
    remaining slots (always L distinct indices). No gradient flows through the choice."""
    if radius <= 0:
        return torch.topk(v, n_render, dim=-1, largest=False).indices
    v, pos = v.detach(), pos.detach()
    # a suppressed particle ranks after every free one: its score plus more than v's range
    lift = (v.max() - v.min()).clamp_min(0) + 1.0
    taken = torch.zeros_like(v, dtype=torch.bool)
    suppressed = torch.zeros_like(taken)
    chosen = []
    for _ in range(n_render):
        key = (v + suppressed.to(v.dtype) * lift).masked_fill(taken, float("inf"))
        idx = key.argmin(dim=-1, keepdim=True)  # [N, 1]
        chosen.append(idx)
        taken.scatter_(1, idx, True)
        at = torch.gather(pos, 1, idx[..., None].expand(-1, -1, pos.shape[-1]))  # [N, 1, 2]
        suppressed |= (pos - at).norm(dim=-1) <= radius
    return torch.cat(chosen, dim=1)
