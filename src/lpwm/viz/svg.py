"""Line charts as inline SVG text (no JavaScript, no external files), for the HTML report."""
from __future__ import annotations

import html
import math
from collections.abc import Sequence

COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About n round tick values covering [lo, hi] (1, 2, 2.5 or 5 times a power of ten apart)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return []
    if hi <= lo:
        return [lo]
    raw = (hi - lo) / max(1, n - 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    start = math.floor(lo / step) * step
    ticks, v = [], start
    while v <= hi + step * 1e-9:
        if v >= lo - step * 1e-9:
            ticks.append(round(v, 12))
        v += step
    return ticks


def _fmt(v: float) -> str:
    if v != 0 and (abs(v) >= 1e5 or abs(v) < 1e-3):
        return f"{v:.1e}"
    return f"{v:.4g}"


def line_chart(series: Sequence[tuple], title: str, width: int = 420, height: int = 240,
               log_y: bool = False, x_label: str = "step") -> str:
    """An SVG chart of `series`, each (label, xs, ys); non-finite points (and, with log_y,
    non-positive ones) are dropped. Returns the <svg> element as a string."""
    clean = []
    for label, xs, ys in series:
        pts = [(float(x), float(y)) for x, y in zip(xs, ys, strict=True)
               if math.isfinite(float(y)) and (not log_y or float(y) > 0)]
        if pts:
            clean.append((label, pts))
    esc = html.escape
    head = (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
            f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="10">'
            f'<text x="{width / 2}" y="13" text-anchor="middle" font-size="12">{esc(title)}</text>')
    if not clean:
        return head + f'<text x="{width / 2}" y="{height / 2}" text-anchor="middle">no data</text></svg>'
    left, right, top, bottom = 52, 10, 22, 34
    xs = [p[0] for _, pts in clean for p in pts]
    ys = [p[1] for _, pts in clean for p in pts]

    def ty(v):
        return math.log10(v) if log_y else v

    x0, x1 = min(xs), max(xs)
    y0, y1 = ty(min(ys)), ty(max(ys))
    if x1 == x0:
        x0, x1 = x0 - 1, x1 + 1
    if y1 == y0:
        y0, y1 = y0 - (abs(y0) * 0.05 or 1), y1 + (abs(y1) * 0.05 or 1)
    pw, ph = width - left - right, height - top - bottom

    def px(x):
        return left + (x - x0) / (x1 - x0) * pw

    def py(y):
        return top + ph - (ty(y) - y0) / (y1 - y0) * ph

    parts = [head, f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="none" stroke="#999"/>']
    for t in nice_ticks(x0, x1):
        parts.append(f'<line x1="{px(t):.1f}" y1="{top + ph}" x2="{px(t):.1f}" y2="{top + ph + 4}" stroke="#666"/>'
                     f'<text x="{px(t):.1f}" y="{top + ph + 14}" text-anchor="middle">{_fmt(t)}</text>')
    if log_y:
        yticks = [10 ** e for e in range(math.floor(y0), math.ceil(y1) + 1) if y0 - 1e-9 <= e <= y1 + 1e-9]
    else:
        yticks = nice_ticks(y0, y1)
    for t in yticks:
        y = py(t)
        parts.append(f'<line x1="{left}" y1="{y:.1f}" x2="{left + pw}" y2="{y:.1f}" stroke="#eee"/>'
                     f'<text x="{left - 4}" y="{y + 3:.1f}" text-anchor="end">{_fmt(t)}</text>')
    parts.append(f'<text x="{left + pw / 2}" y="{height - 4}" text-anchor="middle">{esc(x_label)}</text>')
    for i, (label, pts) in enumerate(clean):
        color = COLORS[i % len(COLORS)]
        coords = " ".join(f"{px(x):.1f},{py(y):.1f}" for x, y in pts)
        if len(pts) == 1:
            parts.append(f'<circle cx="{px(pts[0][0]):.1f}" cy="{py(pts[0][1]):.1f}" r="2.5" fill="{color}"/>')
        else:
            parts.append(f'<polyline points="{coords}" fill="none" stroke="{color}" stroke-width="1.5"/>')
        ly = top + 12 + 12 * i
        parts.append(f'<line x1="{left + pw - 90}" y1="{ly - 3}" x2="{left + pw - 76}" y2="{ly - 3}" '
                     f'stroke="{color}" stroke-width="2"/>'
                     f'<text x="{left + pw - 72}" y="{ly}">{esc(str(label))}</text>')
    parts.append("</svg>")
    return "".join(parts)
