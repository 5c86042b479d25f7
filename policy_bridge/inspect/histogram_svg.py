"""A goal's cosine histogram as a small inline SVG: cheap enough for a hundred goals, and
crisp at any zoom. The counts are drawn on a log scale (log(1 + count)): the few windows near
a goal are what matters, and a linear scale hides them under the bulk."""

from html import escape

import numpy as np

from policy_bridge.inspect.neighbours import HISTOGRAM_BINS

WIDTH, HEIGHT, MARGIN = 520, 120, 22


def shown_range(counts: np.ndarray, marks, margin: float = 0.05) -> tuple[float, float]:
    """The cosines a histogram shows: from its first occupied bin to its last, the marks
    included, widened by ``margin`` on each side and kept inside [-1, 1]."""
    occupied = np.flatnonzero(counts)
    low = min(HISTOGRAM_BINS[occupied[0]], *marks) if occupied.size else min(marks)
    high = max(HISTOGRAM_BINS[occupied[-1] + 1], *marks) if occupied.size else max(marks)
    return max(-1.0, low - margin), min(1.0, high + margin)


def histogram_svg(counts, marks, label: str) -> str:
    """The histogram of ``counts`` over ``HISTOGRAM_BINS``, a red line at each of ``marks``.
    The shown range holds every occupied bin, so every bar is drawn whole."""
    counts = np.asarray(counts)
    low, high = shown_range(counts, marks)
    plot = WIDTH - 2 * MARGIN
    top = float(np.log1p(counts.max()))

    def x(value: float) -> float:
        return MARGIN + plot * (value - low) / (high - low)

    bars = []
    for number in np.flatnonzero(counts).tolist():
        left, right = HISTOGRAM_BINS[number], HISTOGRAM_BINS[number + 1]
        tall = (HEIGHT - 2 * MARGIN) * float(np.log1p(counts[number])) / top
        bars.append(
            f'<rect x="{x(left):.1f}" y="{HEIGHT - MARGIN - tall:.1f}" '
            f'width="{x(right) - x(left):.1f}" '
            f'height="{tall:.1f}" fill="#4c78a8"><title>{left:.3f} to {right:.3f}: '
            f"{int(counts[number])} windows</title></rect>"
        )
    lines = [
        f'<line x1="{x(m):.1f}" x2="{x(m):.1f}" y1="{MARGIN}" y2="{HEIGHT - MARGIN}" '
        f'stroke="#c00" stroke-width="1"><title>{m:.4f}</title></line>'
        for m in marks
    ]
    axis = (
        f'<line x1="{MARGIN}" x2="{WIDTH - MARGIN}" y1="{HEIGHT - MARGIN}" '
        f'y2="{HEIGHT - MARGIN}" stroke="#555"/>'
        f'<text x="{MARGIN}" y="{HEIGHT - 6}" font-size="10">{low:.2f}</text>'
        f'<text x="{WIDTH - MARGIN}" y="{HEIGHT - 6}" font-size="10" text-anchor="end">'
        f"{high:.2f}</text>"
        f'<text x="{WIDTH / 2}" y="{HEIGHT - 6}" font-size="10" text-anchor="middle">cosine to '
        "each window (log counts)</text>"
        f'<text x="{MARGIN}" y="14" font-size="11">{escape(label)}: red lines, its '
        f"{len(marks)} shown</text>"
    )
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" '
        f'viewBox="0 0 {WIDTH} {HEIGHT}" role="img">'
        f"<title>cosines of {escape(label)}</title>{''.join(bars)}{''.join(lines)}{axis}</svg>"
    )
