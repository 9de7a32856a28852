"""Small server-side SVG line plots (no JavaScript, no plotting library)."""

from __future__ import annotations

from collections.abc import Sequence
from html import escape


def line_svg(
    points: Sequence[tuple[float, float]],
    *,
    width: int = 480,
    height: int = 120,
    x_label: str = "",
    y_label: str = "",
    zero_line: bool = False,
) -> str:
    """An inline SVG polyline of `points` with its y range written beside it."""
    if not points:
        return ""
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    x0, x1 = min(xs), max(xs)
    y0, y1 = min(min(ys), 0.0) if zero_line else min(ys), max(ys)
    if y1 == y0:
        y0, y1 = y0 - 1, y1 + 1
    pad = 28

    def sx(x: float) -> float:
        return pad + (x - x0) / ((x1 - x0) or 1) * (width - 2 * pad)

    def sy(y: float) -> float:
        return height - pad / 2 - (y - y0) / (y1 - y0) * (height - pad)

    path = " ".join(f"{sx(x):.1f},{sy(y):.1f}" for x, y in points)
    parts = [
        f'<svg class="plot" viewBox="0 0 {width} {height}" width="{width}" height="{height}"'
        f' role="img" aria-label="{escape(y_label)}">',
        f'<polyline fill="none" stroke="#2463a6" stroke-width="1.5" points="{path}"/>',
        f'<text x="2" y="12" font-size="10">{y1:.3g}</text>',
        f'<text x="2" y="{height - 4}" font-size="10">{y0:.3g}</text>',
        f'<text x="{width - pad}" y="{height - 4}" font-size="10" text-anchor="end">'
        f"{escape(x_label)} {x1:.3g}</text>",
        f'<text x="{width / 2}" y="12" font-size="10" text-anchor="middle">'
        f"{escape(y_label)}</text>",
    ]
    if zero_line and y0 < 0 < y1:
        parts.append(
            f'<line x1="{pad}" x2="{width - pad}" y1="{sy(0):.1f}" y2="{sy(0):.1f}"'
            ' stroke="#999" stroke-dasharray="3,3"/>'
        )
    parts.append("</svg>")
    return "".join(parts)
