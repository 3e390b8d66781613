"""app.cad.sections: what changes between two sections (area, turn about the centroid, sideways shift),
on exact shapely outlines, and the words a refusal uses for it."""

from __future__ import annotations

import pytest
from shapely import affinity
from shapely.geometry import Polygon

from app.cad.sections import best_turn, compare, describe

from .parts import HEXAGON, L_SHAPE

RECTANGLE = Polygon([(0, 0), (4, 0), (4, 2), (0, 2)])


@pytest.mark.parametrize("deg", [-35.0, 7.5, 20.0, 170.0])
def test_the_turn_of_an_outline_without_symmetry_is_found(deg):
    outline = Polygon(L_SHAPE)
    assert best_turn(outline, affinity.rotate(outline, deg, origin="centroid")) == pytest.approx(deg, abs=1e-2)


def test_a_symmetric_outline_is_named_by_its_smallest_turn():
    hexagon = Polygon(HEXAGON)
    assert best_turn(hexagon, affinity.rotate(hexagon, 70.0, origin="centroid")) == pytest.approx(10.0, abs=1e-2)
    # a half turn of a rectangle is no turn at all: nothing to name
    change = compare(RECTANGLE, affinity.rotate(RECTANGLE, 180.0, origin="centroid"), 0.0, 10.0)
    assert change.turn_effect < 1e-6 and "outline changes shape" in describe(change)


def test_compare_separates_area_turn_and_shift():
    outline = Polygon(L_SHAPE)
    moved = affinity.translate(affinity.rotate(outline, -35.0, origin="centroid"), 1.0, 2.0)
    change = compare(outline, moved, 2.0, 12.0)
    assert change.turn_deg == pytest.approx(-35.0, abs=1e-2)
    assert change.shift_mm == pytest.approx(5 ** 0.5) and change.area_change == pytest.approx(0.0, abs=1e-12)
    text = describe(change)
    assert "turns by 35 degrees (clockwise about the axis) from 2 to 12 mm" in text, text
    assert "moves sideways by 2.24 mm from 2 to 12 mm" in text and "a twist and a shear" in text, text
    grown = compare(RECTANGLE, affinity.scale(RECTANGLE, 1.1, 1.1, origin="centroid"), 0.0, 5.0)
    assert grown.area_change == pytest.approx(0.21)
    assert describe(grown).startswith("the section's area grows by 21 % from 0 to 5 mm along the axis (8 to 9.68 mm²): a taper")
    assert describe(grown, shoulders=[5.0]).endswith("a step (a shoulder at 5 mm along the axis)")
    assert describe(grown, end="top").endswith("a chamfered, rounded or slanted end (at the top end)")
