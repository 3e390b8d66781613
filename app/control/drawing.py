"""SVG drawing of a cross-section with its centroid and R_hat (CLI `geometry show --svg`, dashboard).

Written by hand because it is twenty lines of SVG text; a plotting library would add a dependency
to the pure `app.control` layer for no gain.
"""

from __future__ import annotations

from html import escape

import numpy as np

from app.control.geometry import ResolvedSection


def section_svg(section: ResolvedSection, *, size_px: int = 240, title: str | None = None) -> str:
    """The outline in the centroid frame (y up), the centroid as a dot and the R_hat circle dashed."""
    r = section.R_hat_mm
    pad = 0.08 * r
    half = r + pad
    scale = size_px / (2 * half)
    pts = section.vertices_mm
    # decimate very dense outlines for the drawing only
    if len(pts) > 2000:
        pts = pts[:: int(np.ceil(len(pts) / 2000))]
    path = " ".join(f"{(x + half) * scale:.2f},{(half - y) * scale:.2f}" for x, y in pts)
    c = half * scale
    far = pts[np.argmax(np.hypot(pts[:, 0], pts[:, 1]))]
    fx, fy = (far[0] + half) * scale, (half - far[1]) * scale
    label = f"<title>{escape(title)}</title>" if title else ""
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{size_px}" height="{size_px}" '
        f'viewBox="0 0 {size_px} {size_px}" role="img">{label}'
        f'<circle cx="{c:.2f}" cy="{c:.2f}" r="{r * scale:.2f}" fill="none" stroke="#999" stroke-dasharray="4 3"/>'
        f'<polygon points="{path}" fill="#cfe3f7" stroke="#1f5f99" stroke-width="1.5"/>'
        f'<line x1="{c:.2f}" y1="{c:.2f}" x2="{fx:.2f}" y2="{fy:.2f}" stroke="#c0392b" stroke-width="1"/>'
        f'<circle cx="{c:.2f}" cy="{c:.2f}" r="3" fill="#c0392b"/>'
        f'<text x="4" y="{size_px - 6}" font-size="11" font-family="sans-serif" fill="#333">'
        f"R_hat = {r:.2f} mm</text></svg>"
    )
