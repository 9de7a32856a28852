"""Small server-side SVG line plots (no JavaScript, no plotting library)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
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


@dataclass(frozen=True)
class Series:
    """A line through `points`; a None breaks it (a stretch with no data)."""

    points: Sequence[tuple[float, float] | None]
    colour: str = "#2463a6"
    stroke: float = 1.5
    label: str = ""


@dataclass(frozen=True)
class Band:
    """A shaded stretch of x (an episode, a lost stretch), labelled at its top."""

    x0: float
    x1: float
    colour: str
    label: str = ""


def chart_svg(
    series: Sequence[Series],
    *,
    bands: Sequence[Band] = (),
    marks: Sequence[tuple[float, float, str]] = (),
    width: int = 480,
    height: int = 160,
    x_label: str = "",
    y_label: str = "",
    equal_aspect: bool = False,
    legend: Sequence[tuple[str, str]] = (),
) -> str:
    """An inline SVG of several lines over shaded bands, with a legend (the labelled series,
    then `legend`'s (colour, label) pairs); `equal_aspect` keeps one unit the same length in
    x and y (a top view)."""
    pts = [p for s in series for p in s.points if p is not None]
    if not pts:
        return ""
    xs, ys = (
        [p[0] for p in pts] + [b.x0 for b in bands] + [b.x1 for b in bands],
        [p[1] for p in pts],
    )
    x0, x1, y0, y1 = min(xs), max(xs), min(ys), max(ys)
    pad = 28
    if equal_aspect:
        span = max(x1 - x0, (y1 - y0) * (width - 2 * pad) / (height - pad), 1e-6)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        x0, x1 = cx - span / 2, cx + span / 2
        y_span = span * (height - pad) / (width - 2 * pad)
        y0, y1 = cy - y_span / 2, cy + y_span / 2
    if x1 == x0:
        x0, x1 = x0 - 1, x1 + 1
    if y1 == y0:
        y0, y1 = y0 - 1, y1 + 1

    def sx(x: float) -> float:
        return pad + (x - x0) / (x1 - x0) * (width - 2 * pad)

    def sy(y: float) -> float:
        return height - pad / 2 - (y - y0) / (y1 - y0) * (height - pad)

    parts = [
        f'<svg class="plot" viewBox="0 0 {width} {height}" width="{width}" height="{height}"'
        f' role="img" aria-label="{escape(y_label)}">'
    ]
    for b in bands:
        bw = max(0.5, sx(b.x1) - sx(b.x0))
        parts.append(
            f'<rect x="{sx(b.x0):.1f}" y="{pad / 2:.1f}" width="{bw:.1f}"'
            f' height="{height - pad:.1f}" fill="{b.colour}" fill-opacity="0.25">'
            f"<title>{escape(b.label)}</title></rect>"
        )
        if b.label:
            parts.append(
                f'<text x="{sx(b.x0) + 1:.1f}" y="{pad / 2 + 9:.1f}" font-size="9">'
                f"{escape(b.label)}</text>"
            )
    for s in series:
        for run in _runs(s.points):
            path = " ".join(f"{sx(x):.1f},{sy(y):.1f}" for x, y in run)
            parts.append(
                f'<polyline fill="none" stroke="{s.colour}" stroke-width="{s.stroke}"'
                f' points="{path}"/>'
            )
    for x, y, text in marks:
        parts.append(
            f'<circle cx="{sx(x):.1f}" cy="{sy(y):.1f}" r="2.5" fill="#222"/>'
            f'<text x="{sx(x) + 3:.1f}" y="{sy(y) - 3:.1f}" font-size="9">{escape(text)}</text>'
        )
    lx = pad
    for colour, label in [*((s.colour, s.label) for s in series if s.label), *legend]:
        parts.append(
            f'<rect x="{lx}" y="{height - 10}" width="8" height="8" fill="{colour}"/>'
            f'<text x="{lx + 10}" y="{height - 3}" font-size="9">{escape(label)}</text>'
        )
        lx += 14 + 6 * len(label)
    parts += [
        f'<text x="2" y="12" font-size="10">{y1:.3g}</text>',
        f'<text x="2" y="{height - 14}" font-size="10">{y0:.3g}</text>',
        f'<text x="{width - pad}" y="{height - 3}" font-size="10" text-anchor="end">'
        f"{escape(x_label)} {x0:.3g} – {x1:.3g}</text>",
        f'<text x="{width / 2}" y="12" font-size="10" text-anchor="middle">'
        f"{escape(y_label)}</text>",
        "</svg>",
    ]
    return "".join(parts)


def _runs(points: Sequence[tuple[float, float] | None]) -> list[list[tuple[float, float]]]:
    runs: list[list[tuple[float, float]]] = [[]]
    for p in points:
        if p is None:
            if runs[-1]:
                runs.append([])
        else:
            runs[-1].append(p)
    return [r for r in runs if r]
