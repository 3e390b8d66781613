"""How two sections of a part differ, in the words a refusal uses: a taper, a step, a twist, a shear.

A peg must have the same section at every height (docs/method.md, "Step 11"). When it has not, the
refusal says what changes between two sections cut at two heights along the insertion axis:

- the area (a cone or a frustum: a **taper**; a shoulder between two caps: a **step**; either only
  near one end: a **chamfered, rounded or slanted end**);
- with the same area, the outline's rotation about its centroid (a **twist**) and the centroid's
  sideways movement (a **shear**: an oblique prism, or a part read along the wrong axis).

shapely measures the areas and symmetric differences; the turn is found by a grid over a full turn
refined by scipy's bounded scalar minimiser (a regular polygon matches itself at several turns: the
smallest is the one named).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar
from shapely import affinity
from shapely.geometry import Polygon

#: A change of area, a turn or a shift is named when it alone moves this fraction of the section's
#: area (symmetric difference); half of mesh.SECTION_TOL, so that whatever fails that test is named.
NAMED_CHANGE = 2.5e-3
#: Grid step of the turn search [degrees] before the local refinement.
TURN_GRID_DEG = 1.0


@dataclass(frozen=True)
class SectionChange:
    """The section at `upper_mm` against the one at `lower_mm` (mm along the axis from the part's bottom)."""

    lower_mm: float
    upper_mm: float
    lower_area_mm2: float
    upper_area_mm2: float
    #: the rotation [degrees, counter-clockwise about the axis] that best maps the lower outline onto the upper
    turn_deg: float
    #: how far the centroid moves sideways [mm]
    shift_mm: float
    #: what the turn and the shift each change, as a fraction of the lower section's area (symmetric difference)
    turn_effect: float
    shift_effect: float

    @property
    def area_change(self) -> float:
        """A_upper / A_lower - 1."""
        return self.upper_area_mm2 / self.lower_area_mm2 - 1.0


def _centred(poly: Polygon) -> Polygon:
    c = poly.centroid
    return affinity.translate(poly, -c.x, -c.y)


def _mismatch(a: Polygon, b: Polygon) -> float:
    return float(a.symmetric_difference(b).area / b.area)


def best_turn(lower: Polygon, upper: Polygon) -> float:
    """The turn [degrees, in (-180, 180]] of `lower` about its centroid that best matches `upper` (centroids
    aligned); of turns that match equally well (a symmetric outline), the smallest."""
    a, b = _centred(lower), _centred(upper)

    def cost(deg: float) -> float:
        return _mismatch(affinity.rotate(a, deg, origin=(0.0, 0.0)), b)

    grid = np.arange(-180.0, 180.0, TURN_GRID_DEG)
    costs = np.array([cost(d) for d in grid])
    # a symmetric outline has several equal minima: take the grid minima within float noise of the best
    tied = grid[costs <= costs.min() + 1e-9 + 1e-3 * costs.min()]
    start = float(tied[np.argmin(np.abs(tied))])
    refined = minimize_scalar(cost, bounds=(start - TURN_GRID_DEG, start + TURN_GRID_DEG), method="bounded",
                              options={"xatol": 1e-3})
    turn = float(refined.x) if refined.fun <= cost(start) else start
    return turn - 360.0 * round(turn / 360.0)


def compare(lower: Polygon, upper: Polygon, lower_mm: float, upper_mm: float) -> SectionChange:
    """How the section `upper` (cut at `upper_mm`) differs from `lower` (cut at `lower_mm`)."""
    turn = best_turn(lower, upper)
    a = _centred(lower)
    shift = np.subtract(upper.centroid.coords[0], lower.centroid.coords[0])
    return SectionChange(
        lower_mm=lower_mm, upper_mm=upper_mm, lower_area_mm2=float(lower.area), upper_area_mm2=float(upper.area),
        turn_deg=turn, shift_mm=float(np.hypot(*shift)),
        turn_effect=_mismatch(affinity.rotate(a, turn, origin=(0.0, 0.0)), a),
        shift_effect=_mismatch(affinity.translate(lower, *shift), lower),
    )


def describe(change: SectionChange, *, shoulders: Sequence[float] = (), end: str | None = None) -> str:
    """The change as a clause of a refusal: what changes, between which heights, and what that makes the part.

    `shoulders`: heights [mm from the bottom] of caps between the part's ends, where a change of area is
    a step, not a taper; `end`: "bottom", "top" or "both" when the faces off the axis lie only near that
    end (a chamfer).
    """
    between = f"from {change.lower_mm:.3g} to {change.upper_mm:.3g} mm along the axis"
    length = change.upper_mm - change.lower_mm
    if abs(change.area_change) > NAMED_CHANGE:
        how = "grows" if change.area_change > 0 else "shrinks"
        at = ", ".join(f"{h:.3g}" for h in shoulders[:3]) + (", ..." if len(shoulders) > 3 else "")
        what = (f"a chamfered, rounded or slanted end (at the {end} end)" if end in ("bottom", "top")
                else "chamfered, rounded or slanted ends (at both ends)" if end
                else f"a step (a shoulder at {at} mm along the axis)" if shoulders else "a taper")
        return (f"the section's area {how} by {abs(change.area_change) * 100:.3g} % {between} "
                f"({change.lower_area_mm2:.4g} to {change.upper_area_mm2:.4g} mm²): {what}")
    clauses, names = [], []
    if change.turn_effect > NAMED_CHANGE:
        sense = "counter-clockwise" if change.turn_deg > 0 else "clockwise"
        clauses.append(f"the outline turns by {abs(change.turn_deg):.3g} degrees ({sense} about the axis) {between}")
        names.append("a twist")
    if change.shift_effect > NAMED_CHANGE:
        lean = f" ({math.degrees(math.atan2(change.shift_mm, length)):.3g} degrees off the axis)" if length > 0 else ""
        clauses.append(f"the section moves sideways by {change.shift_mm:.3g} mm {between}{lean}")
        names.append("a shear (an oblique part, or one read along another axis)")
    if not clauses:
        return (f"the outline changes shape {between} (its area within {abs(change.area_change) * 100:.2g} %, "
                "no turn or sideways shift explains it)")
    same_area = f" while its area stays within {max(abs(change.area_change) * 100, 0.01):.2g} %"
    return f"{' and '.join(clauses)}{same_area}: {' and '.join(names)}"
