"""Objects beyond the paper's presets for the simulation tests: convex and non-convex polygons,
anisotropic sections and unions."""

import math


def _obj(name, section, depth=20.0, clearance=0.1):
    return {"name": name, "section": section, "depth_mm": depth, "clearance_mm": clearance}


ELLIPSE = [[9.0 * math.cos(2 * math.pi * k / 24), 4.5 * math.sin(2 * math.pi * k / 24)] for k in range(24)]

EXTRA_SHAPES = {
    "hexagon": _obj("X-hexagon", {"kind": "regular_polygon", "sides": 6, "circumradius_mm": 8.0}),
    "scalene": _obj("X-scalene", {"kind": "polygon", "vertices_mm": [[0, 0], [16, 0], [4, 11]]}),
    "ellipse": _obj("X-ellipse", {"kind": "polygon", "vertices_mm": ELLIPSE}, depth=25.0),
    "l-shape": _obj("X-l-shape", {"kind": "polygon", "vertices_mm": [[0, 0], [16, 0], [16, 6], [6, 6], [6, 14], [0, 14]]}),
    "cross": _obj(
        "X-cross",
        {"kind": "union", "parts": [{"kind": "rectangle", "width_mm": 18, "height_mm": 6}, {"kind": "rectangle", "width_mm": 6, "height_mm": 18}]},
    ),
    "keyed-circle": _obj(
        "X-keyed-circle",
        {"kind": "union", "parts": [{"kind": "circle", "radius_mm": 6.0}, {"kind": "rectangle", "width_mm": 4, "height_mm": 4, "offset_mm": [7.0, 0]}]},
    ),
}
