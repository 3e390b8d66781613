"""MuJoCo peg-in-hole scene generated from an assembly object (method.md section 6).

What is built, in the hole frame {H} (origin on the nominal hole axis at the top surface, Z up):

- The hole block: the region between an outer square and the hole outline (the peg outline offset
  outward by the clearance, edges parallel). Two layers, the walls (from the floor to the chamfer)
  and the top layer (around the chamfer's top outline), each split into convex pieces: a band 2 mm
  wide along the outline with one piece per edge (the two triangles of the triangulation over that
  edge merged; a box when both its ends are convex corners), then the constrained Delaunay
  triangulation of the rest, each triangle extruded to a prism. The chamfer is one convex wedge
  per hole edge (45 degrees, `chamfer_mm` wide and deep); a floor box closes the hole
  `floor_gap_mm` below the full insertion depth L. The walls' pieces beyond the band are drawn but
  do not collide (`hidden_block_collides`): no element can reach them.
- The peg: distributed contact elements on its side surface, spheres whose outermost point lies on
  the surface, at `rows` heights over the bottom L of the peg and spaced along the outline (at most
  `max_element_mm` apart, one edge's elements all share its normal). Each one's normal stiffness is
  the foundation modulus times its patch area (k dA, N/m), so that the summed contact force is the
  Winkler integral of eq. 6 (fpm.py) in midpoint quadrature. The rows are placed so that the
  quadrature's zeroth and second height moments are exact at l = L (sum dA = perimeter * L and
  sum s^2 dA = perimeter * L^3/12), which makes the lateral and the tilt stiffness match k R L s
  and k R L^3/12 s by construction. A ring of tip elements rounds the bottom edge; it collides
  with the chamfer, the top surface and the floor only, so that it does not change the Winkler sum
  in the straight part of the hole.
- The robot: a body whose frame is the TCP (at the peg tip), moved by six joints (x, y, z slides,
  then x, y, z hinges: R = Rx Ry Rz) under stiff position servos whose targets are integrated from
  the commanded increments (intvelocity actuators: a commanded increment is executed as a ramp
  over the control period, as a robot interpolates it). The robot's weight is compensated
  (gravcomp); its stiffness is finite (`robot_stiffness_*`), in series with the contact as on a
  real cell.
- The wrist sensor: force and torque sensors at the top of the peg, which is welded to the robot
  body, so that they read the wrench between flange and peg (the peg's weight and inertia
  included).

MuJoCo's direct contact stiffness (negative solref) is in acceleration units: with a constant
impedance d and elliptic cones the static force of a contact is stiffness / ((1 - d) w) times its
penetration, with w the peg body's translational inverse weight `body_invweight0` (one number for
every contact of the peg). The builder compiles the model, reads w, and writes each element's
solref so that its force per metre of penetration is exactly k dA.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient

from app.control.controller import reject_unknown_fields
from app.control.geometry import Assembly, ResolvedSection

# collision bits: side elements collide with everything, tip elements with all but the walls
BIT_WALL, BIT_TOP = 1, 2


@dataclass(frozen=True)
class SceneConfig:
    """Scene parameters (documented in docs/method.md, "Simulation")."""

    #: physics timestep [s]
    timestep_s: float = 0.001
    #: rows of side contact elements over the bottom L of the peg
    rows: int = 4
    #: largest spacing of the contact elements along the outline [mm]
    max_element_mm: float = 8.0
    #: radius of the side contact elements [mm]
    element_radius_mm: float = 0.5
    #: radius of the tip elements [mm]
    tip_radius_mm: float = 0.5
    #: tip element stiffness as a multiple of a side element's (it only meets the chamfer and floor)
    tip_stiffness_factor: float = 4.0
    #: curved outlines are simplified to this tolerance for the simulation [mm]
    outline_tolerance_mm: float = 0.1
    #: chamfer width = depth [mm] (45 degrees)
    chamfer_mm: float = 1.0
    #: gap between the peg tip at full insertion and the hole floor [mm]
    floor_gap_mm: float = 1.0
    #: width of the band of small wall pieces along the hole outline [mm]
    band_mm: float = 2.0
    #: margin of the outer square beyond the chamfer [mm]
    block_margin_mm: float = 3.0
    #: the wall layer's pieces outside the band lie behind its 2 mm and under the top layer, where no
    #: element can reach (penetrations are micrometres): they are drawn but do not collide, which spares
    #: MuJoCo's midphase their long triangles, whose boxes reach over the hole. True: they collide, as
    #: they did before (docs/benchmarks.md, step 14)
    hidden_block_collides: bool = False
    #: the tip ring in a body of its own and/or the side elements in `contact_sectors` bodies (runs of
    #: columns along the outline), welded to the peg (no joint, no mass, the same dynamics), so that
    #: MuJoCo's midphase walks smaller trees; measured, neither pays on every shape, so both are off
    #: (docs/benchmarks.md, step 14)
    tip_ring_body: bool = False
    contact_sectors: int = 1
    #: peg length above the hole depth L, up to the sensor [mm]
    peg_extra_length_mm: float = 10.0
    #: peg density [kg/m^3] (steel)
    peg_density: float = 7800.0
    #: mass [kg] and rotational inertia [kg m^2] of the robot's moving part (an abstract servo
    #: body at the TCP; it sits above the sensor, so the sensor does not see it)
    robot_mass_kg: float = 1.0
    robot_inertia_kgm2: float = 1e-3
    #: servo stiffness of the robot at the TCP, translation [N/m] and rotation [N m/rad]
    robot_stiffness_n_per_m: float = 1.0e6
    robot_stiffness_nm_per_rad: float = 1.0e3
    #: damping ratio of the robot servo
    robot_damping_ratio: float = 1.0
    #: fraction of the control period over which the robot executes an increment (then it settles)
    ramp_fraction: float = 1.0
    #: contact impedance d (constant: solimp = d d ...)
    contact_impedance: float = 1e-4
    #: contact damping as a time constant: damping = stiffness * this [s]
    contact_damping_s: float = 5e-4
    #: ratio of frictional to normal constraint impedance (MuJoCo impratio; high: little creep)
    impratio: float = 100.0
    #: solver settings
    solver: str = "Newton"
    iterations: int = 50
    tolerance: float = 1e-8

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SceneConfig":
        reject_unknown_fields(cls, d, "scene config")
        return cls(**d)


class SceneError(ValueError):
    """The object cannot be simulated with these settings (a readable reason)."""


# ---------------------------------------------------------------------------------------------
# Planar geometry


def sim_outline(section: ResolvedSection, tolerance_mm: float) -> np.ndarray:
    """The outline used in simulation (mm, centroid frame, CCW, not closed): curves simplified."""
    v = section.vertices_mm
    if len(v) > 16:
        v = _simplify_greedy(v, tolerance_mm)
    v = np.asarray(orient(Polygon(v), sign=1.0).exterior.coords)[:-1]
    # drop vertices on a straight line (simplify keeps some on exact polygons)
    keep = []
    for i in range(len(v)):
        a, b, c = v[i - 1], v[i], v[(i + 1) % len(v)]
        cross = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])
        if abs(cross) > 1e-12 * max(1.0, np.hypot(*(c - a)) ** 2):
            keep.append(i)
    return v[keep]


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z component of the cross product of rows of 2-vectors."""
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def _simplify_greedy(v: np.ndarray, tol: float) -> np.ndarray:
    """Keep as few vertices as a greedy walk needs so that every dropped vertex is within `tol` of
    its chord; the walk starts at the sharpest corner (so a rectangle's corners survive)."""
    t, _, _ = edge_frames(v)
    prev = np.roll(t, 1, axis=0)
    turn = np.abs(np.arctan2(_cross2(prev, t), np.sum(prev * t, axis=1)))
    v = np.roll(v, -int(np.argmax(turn)), axis=0)
    pts = np.vstack([v, v[:1]])
    n = len(v)
    keep = [0]
    i = 0
    while i < n:
        j = i + 2
        best = i + 1
        while j <= n:
            a, b = pts[i], pts[j]
            ab = b - a
            ln = math.hypot(ab[0], ab[1])
            mid = pts[i + 1 : j] - a
            dist = np.abs(ab[0] * mid[:, 1] - ab[1] * mid[:, 0]) / ln
            if dist.max() > tol:
                break
            best = j
            j += 1
        i = best
        if i < n:
            keep.append(i)
    return v[keep]


def edge_frames(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit tangents, outward unit normals and lengths of the edges v_i -> v_{i+1} of a CCW outline."""
    e = np.roll(v, -1, axis=0) - v
    length = np.hypot(e[:, 0], e[:, 1])
    t = e / length[:, None]
    n = np.column_stack([t[:, 1], -t[:, 0]])
    return t, n, length


def mitre_offset(v: np.ndarray, dist: float) -> np.ndarray:
    """Offset a CCW outline outward by `dist` keeping every edge parallel (mitre joins)."""
    _, n, _ = edge_frames(v)
    n_prev = np.roll(n, 1, axis=0)
    denom = 1.0 + np.sum(n * n_prev, axis=1)
    if np.any(denom < 0.05):
        raise SceneError("the outline has a corner too sharp for a mitre offset (below about 18 degrees)")
    return v + dist * (n + n_prev) / denom[:, None]


def offset_is_valid(v: np.ndarray, w: np.ndarray) -> bool:
    """Does the offset outline w keep every edge's direction and stay a simple polygon?"""
    e0 = np.roll(v, -1, axis=0) - v
    e1 = np.roll(w, -1, axis=0) - w
    if np.any(np.sum(e0 * e1, axis=1) <= 0):
        return False
    return bool(Polygon(w).is_valid)


def triangulate(outer: np.ndarray, hole: np.ndarray) -> list[np.ndarray]:
    """Constrained Delaunay triangles (3, 2) of the region between an outer ring and a hole outline."""
    region = Polygon(outer, [hole])
    tris = shapely.constrained_delaunay_triangles(region)
    out = [np.asarray(t.exterior.coords)[:3] for t in tris.geoms]
    area = sum(Polygon(t).area for t in out)
    if abs(area - region.area) > 1e-6 * region.area:
        raise SceneError("triangulating the hole block failed (area mismatch)")
    return out


def second_moments(v: np.ndarray) -> tuple[float, float, float]:
    """Area second moments about the centroid of a CCW polygon (mm^4): Jxx = int y^2, Jyy = int x^2, Jxy."""
    x, y = v[:, 0], v[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cr = x * y1 - x1 * y
    area = cr.sum() / 2
    cx = ((x + x1) * cr).sum() / (6 * area)
    cy = ((y + y1) * cr).sum() / (6 * area)
    jxx = ((y * y + y * y1 + y1 * y1) * cr).sum() / 12 - area * cy * cy
    jyy = ((x * x + x * x1 + x1 * x1) * cr).sum() / 12 - area * cx * cx
    jxy = ((x * y1 + 2 * x * y + 2 * x1 * y1 + x1 * y) * cr).sum() / 24 - area * cx * cy
    return float(jxx), float(jyy), float(jxy)


# ---------------------------------------------------------------------------------------------
# Contact elements


@dataclass(frozen=True)
class Elements:
    """Contact elements in the peg (= TCP) frame [m]: sphere centres, normals, stiffness [N/m]."""

    centre: np.ndarray  # (N, 3)
    normal: np.ndarray  # (N, 2)
    radius: np.ndarray  # (N,)
    stiffness: np.ndarray  # (N,) k * patch area (tip elements: times tip_stiffness_factor)
    is_tip: np.ndarray  # (N,) bool
    column: np.ndarray  # (N,) position index along the outline (same for every row)
    row_heights: np.ndarray  # heights of the side rows above the tip [m]


def row_heights(depth_m: float, rows: int) -> np.ndarray:
    """Heights above the tip of the side rows: midpoints scaled so that sum s^2 = L^2/12 * rows."""
    s = ((np.arange(rows) + 0.5) / rows - 0.5) * depth_m
    if rows > 1:
        s = s / math.sqrt(1.0 - 1.0 / rows**2)
    return depth_m / 2 + s


#: smallest contact sphere [mm] (a neck thinner than twice this still gets spheres this small)
MIN_ELEMENT_RADIUS_MM = 0.01


def fit_radius(outline_mm: np.ndarray, points_mm: np.ndarray, normals: np.ndarray, r_max_mm: float) -> np.ndarray:
    """Per surface point, a sphere radius <= r_max that touches the surface there from inside and
    keeps clear of every other part of the outline: half the largest sphere tangent there (centre
    p - R n at least R from every edge), so a gap of the same size is left to the far wall. A sphere
    that reached through a neck or across a spike would press on the opposite wall. Bisection over
    shapely distances (no library gives this radius directly)."""
    ring = Polygon(outline_mm).exterior

    def fits(r: np.ndarray) -> np.ndarray:
        centres = shapely.points(points_mm - r[:, None] * normals)
        return shapely.distance(ring, centres) >= r * (1 - 1e-6)

    r = np.full(len(points_mm), 2.0 * r_max_mm)
    ok = fits(r)
    lo, hi = np.zeros_like(r), r.copy()
    for _ in range(30 if not ok.all() else 0):
        mid = 0.5 * (lo + hi)
        good = fits(mid)
        lo, hi = np.where(good, mid, lo), np.where(good, hi, mid)
    # half the largest tangent sphere: it then keeps a gap of the same size to the far wall
    return np.maximum(np.where(ok, r_max_mm, np.minimum(r_max_mm, 0.5 * lo)), MIN_ELEMENT_RADIUS_MM)


def make_elements(outline_mm: np.ndarray, asm: Assembly, cfg: SceneConfig) -> Elements:
    _, n, length = edge_frames(outline_mm)
    pieces = np.maximum(1, np.ceil(length / cfg.max_element_mm).astype(int))
    idx = np.repeat(np.arange(len(outline_mm)), pieces)
    starts = np.concatenate([[0], np.cumsum(pieces)[:-1]])
    frac = (np.arange(idx.size) - np.repeat(starts, pieces) + 0.5) / np.repeat(pieces, pieces)
    nxt = np.roll(outline_mm, -1, axis=0)
    xy = (outline_mm[idx] + (nxt[idx] - outline_mm[idx]) * frac[:, None]) * 1e-3
    nrm = n[idx]
    arc = (length / pieces)[idx] * 1e-3
    big_l = asm.depth_m
    heights = row_heights(big_l, cfg.rows)
    # each sphere as large as configured but no larger than fits inside the peg (narrow necks, spikes)
    r_side = fit_radius(outline_mm, xy * 1e3, nrm, cfg.element_radius_mm) * 1e-3
    r_tip = fit_radius(outline_mm, xy * 1e3, nrm, cfg.tip_radius_mm) * 1e-3
    centres, normals, radii, stiff, tip = [], [], [], [], []
    cols = np.arange(len(xy))
    patch_h = big_l / cfg.rows
    for h in heights:
        c = xy - r_side[:, None] * nrm
        centres.append(np.column_stack([c, np.full(len(c), h)]))
        normals.append(nrm)
        radii.append(r_side)
        stiff.append(asm.k * arc * patch_h)
        tip.append(np.zeros(len(c), bool))
    c = xy - r_tip[:, None] * nrm
    centres.append(np.column_stack([c, r_tip]))
    normals.append(nrm)
    radii.append(r_tip)
    stiff.append(asm.k * arc * patch_h * cfg.tip_stiffness_factor)
    tip.append(np.ones(len(c), bool))
    return Elements(
        centre=np.concatenate(centres),
        normal=np.concatenate(normals),
        radius=np.concatenate(radii),
        stiffness=np.concatenate(stiff),
        is_tip=np.concatenate(tip),
        column=np.tile(cols, cfg.rows + 1),
        row_heights=heights,
    )


# ---------------------------------------------------------------------------------------------
# MJCF


def _f(x: float) -> str:
    return f"{x:.10g}"


def _vec(v) -> str:
    return " ".join(_f(float(x)) for x in v)


def _prism(poly_mm: np.ndarray, z0: float, z1: float) -> np.ndarray:
    t = poly_mm * 1e-3
    n = len(t)
    return np.vstack([np.column_stack([t, np.full(n, z0)]), np.column_stack([t, np.full(n, z1)])])


def _band(outline: np.ndarray, inner: np.ndarray, width_mm: float) -> np.ndarray:
    """Outer ring of the band along `inner` (an offset of `outline`): the widest valid mitre offset
    up to `width_mm`."""
    w = width_mm
    while w >= 0.1:
        band = inner + (mitre_offset(outline, 1.0) - outline) * w
        if offset_is_valid(inner, band):
            return band
        w *= 0.5
    raise SceneError("no valid wall band for this outline (concave corners too tight)")


# ---------------------------------------------------------------------------------------------
# The hole block (step 11 moved this out of build_scene): convex pieces around the hole outline.
# `build_hole_block` tries the construction with edges parallel to the peg's (mitre offsets, one
# piece per edge); where an outline's concave corners are too tight for that (a figure-eight's
# cusps, narrow necks) it falls back to `_buffer_hole_block`, which decomposes shapely buffers.


@dataclass
class HoleBlock:
    """The hole's geoms: MJCF mesh assets and geoms by part (walls, entrance, block)."""

    hole: np.ndarray  # hole outline (peg outline offset by the clearance) [mm]
    chamfer_mm: float  # chamfer used (may be reduced for tight concave corners)
    half_mm: float  # half side of the outer square
    meshes: list[str] = field(default_factory=list)
    parts: dict[str, list[str]] = field(default_factory=lambda: {"walls": [], "entrance": [], "block": []})
    construction: str = "mitre"

    def add_mesh(self, part: str, name: str, verts: np.ndarray, conaff: int, rgba: str) -> None:
        self.meshes.append(f'<mesh name="{name}" vertex="{_vec(verts.reshape(-1))}"/>')
        self.parts[part].append(
            f'<geom type="mesh" mesh="{name}" contype="0" conaffinity="{conaff}" priority="0" group="1" rgba="{rgba}"/>'
        )

    def add_floor(self, z_floor: float) -> None:
        floor_half_t = 1e-3
        half = self.half_mm
        self.parts["block"].append(
            f'<geom type="box" size="{_f(half * 1e-3)} {_f(half * 1e-3)} {_f(floor_half_t)}" '
            f'pos="0 0 {_f(z_floor - floor_half_t)}" contype="0" conaffinity="{BIT_TOP}" priority="0" group="1" rgba="0.5 0.5 0.55 1"/>'
        )


#: the chamfer is at most this fraction of the hole depth (a 1 mm chamfer would swallow a 1 mm hole)
CHAMFER_MAX_DEPTH_FRACTION = 0.05
#: curves are simplified to at most this fraction of R_hat (0.1 mm would turn a 0.3 mm pin into a square)
OUTLINE_MAX_TOL_FRACTION = 0.02


def build_hole_block(outline: np.ndarray, c: float, z_floor: float, cfg: SceneConfig, depth_mm: float) -> HoleBlock:
    """The hole block for a peg outline and clearance c [mm], floor at z_floor [m]."""
    chamfer = min(cfg.chamfer_mm, CHAMFER_MAX_DEPTH_FRACTION * depth_mm)
    try:
        return _mitre_hole_block(outline, c, z_floor, cfg, chamfer)
    except SceneError:
        return _buffer_hole_block(outline, c, z_floor, cfg, chamfer)


def _mitre_hole_block(outline: np.ndarray, c: float, z_floor: float, cfg: SceneConfig, chamfer_mm: float) -> HoleBlock:
    hole = mitre_offset(outline, c)
    if not offset_is_valid(outline, hole):
        raise SceneError(f"clearance {c} mm: the offset hole outline is not valid for this shape")
    w_c = chamfer_mm
    while True:
        top = mitre_offset(outline, c + w_c)
        if offset_is_valid(outline, top):
            break
        w_c *= 0.5
        if w_c < 0.05:
            raise SceneError("no valid chamfer for this outline (concave corners too tight)")
    bands = {"wall": _band(outline, hole, cfg.band_mm), "top": _band(outline, top, cfg.band_mm)}
    half = float(max(np.max(np.abs(b)) for b in bands.values())) + cfg.block_margin_mm
    square = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    zc = -w_c * 1e-3

    # geoms of the hole (all in the world body): the wall band, the entrance (chamfer and top band)
    # and the rest of the block
    block = HoleBlock(hole=hole, chamfer_mm=w_c, half_mm=half)
    parts, add_mesh = block.parts, block.add_mesh

    # Each layer: a band of convex quads along the inner outline (pairs of triangles of the
    # triangulation merged, edges parallel to the outline), then the triangulated rest out to the
    # square. The band keeps every piece that an element can touch small and tight, which is what
    # keeps MuJoCo's collision tests few.
    t_in, _, _ = edge_frames(outline)
    convex = _cross2(np.roll(t_in, 1, axis=0), t_in) > 0  # convex vertices of the outline (CCW)
    for layer, inner, z0, z1, bit, part in (
        ("wall", hole, z_floor, zc, BIT_WALL, "walls"),
        ("top", top, zc, 0.0, BIT_TOP, "entrance"),
    ):
        band = bands[layer]
        _, nrm, ln = edge_frames(inner)
        thick = float(np.min(np.sum((band - inner) * nrm, axis=1)))  # band width actually used
        for i in range(len(inner)):
            j = (i + 1) % len(inner)
            if convex[i] and convex[j]:
                # both ends convex: the piece may be a box (MuJoCo's sphere-box test is analytic)
                centre = 0.5 * (inner[i] + inner[j]) + 0.5 * thick * nrm[i]
                ang = 0.5 * math.atan2(nrm[i, 1], nrm[i, 0])
                parts[part].append(
                    f'<geom type="box" size="{_f(thick * 5e-4)} {_f(ln[i] * 5e-4)} {_f((z1 - z0) / 2)}" '
                    f'pos="{_vec([centre[0] * 1e-3, centre[1] * 1e-3, (z0 + z1) / 2])}" '
                    f'quat="{_f(math.cos(ang))} 0 0 {_f(math.sin(ang))}" contype="0" conaffinity="{bit}" '
                    f'priority="0" group="1" rgba="0.6 0.6 0.65 1"/>'
                )
            else:
                quad = np.array([inner[i], inner[j], band[j], band[i]])
                add_mesh(part, f"{layer}band{i}", _prism(quad, z0, z1), bit, "0.6 0.6 0.65 1")
        rest_bit = bit if layer == "top" or cfg.hidden_block_collides else 0
        for i, tri in enumerate(triangulate(square, band)):
            add_mesh("block", f"{layer}{i}", _prism(tri, z0, z1), rest_bit, "0.6 0.6 0.65 1")
    nv = len(hole)
    for i in range(nv):
        j = (i + 1) % nv
        a, b = hole[i] * 1e-3, hole[j] * 1e-3
        a2, b2 = top[i] * 1e-3, top[j] * 1e-3
        wedge = np.array([[*a, zc], [*b, zc], [*b2, zc], [*a2, zc], [*a2, 0.0], [*b2, 0.0]])
        add_mesh("entrance", f"chamfer{i}", wedge, BIT_WALL | BIT_TOP, "0.75 0.6 0.4 1")
    block.add_floor(z_floor)
    return block


def _buffer_hole_block(outline: np.ndarray, c: float, z_floor: float, cfg: SceneConfig, chamfer_mm: float) -> HoleBlock:
    """The hole block from shapely buffers, for outlines whose mitre offsets are not valid.

    The hole is the peg outline buffered by the clearance (mitre joins: the walls stay parallel to
    the peg's edges; a spike sharper than the mitre limit is bevelled, which only widens the hole
    at its tip). Each layer is a band of width `band_mm` around its inner outline and the rest out
    to the square, both split by shapely's constrained Delaunay triangulation into triangles, each
    extruded to a prism (convex, as MuJoCo needs). The chamfer is the triangulated ring between the
    hole and the hole buffered by the chamfer width, each triangle's top following the 45 degree
    surface: its vertices on the hole at the chamfer's foot, those on the outer ring at the top.
    No library builds such a decomposition, hence this code; shapely does the polygon work.
    """
    hole_poly = orient(Polygon(outline).buffer(c, join_style="mitre", mitre_limit=MITRE_LIMIT), sign=1.0)
    hole = np.asarray(hole_poly.exterior.coords)[:-1]
    w_c = chamfer_mm
    top_poly = orient(hole_poly.buffer(w_c, join_style="mitre", mitre_limit=MITRE_LIMIT), sign=1.0)
    bands = {name: Polygon(p.buffer(cfg.band_mm, join_style="mitre", mitre_limit=MITRE_LIMIT).exterior)
             for name, p in (("wall", hole_poly), ("top", top_poly))}
    half = float(max(np.max(np.abs(np.asarray(b.exterior.coords))) for b in bands.values())) + cfg.block_margin_mm
    square = Polygon([(-half, -half), (half, -half), (half, half), (-half, half)])
    zc = -w_c * 1e-3
    block = HoleBlock(hole=hole, chamfer_mm=w_c, half_mm=half, construction="buffer")
    grey = "0.6 0.6 0.65 1"
    for layer, inner, z0, z1, bit, part in (
        ("wall", hole_poly, z_floor, zc, BIT_WALL, "walls"),
        ("top", top_poly, zc, 0.0, BIT_TOP, "entrance"),
    ):
        band = bands[layer]
        rest_bit = bit if layer == "top" or cfg.hidden_block_collides else 0  # see SceneConfig
        for name, region, where, conaff in ((f"{layer}band", band.difference(inner), part, bit), (layer, square.difference(band), "block", rest_bit)):
            for i, tri in enumerate(_triangles(region)):
                block.add_mesh(where, f"{name}{i}", _prism(tri, z0, z1), conaff, grey)
    ring = hole_poly.exterior
    for i, tri in enumerate(_triangles(top_poly.difference(hole_poly))):
        rise = np.clip(shapely.distance(ring, shapely.points(tri)) / w_c, 0.0, 1.0) * w_c * 1e-3
        keep = rise > 1e-9  # vertices on the hole's ring are the chamfer's foot (at zc)
        if not keep.any():
            continue  # a triangle on the hole's own ring (at a tight corner): no chamfer material above zc
        bottom = np.column_stack([tri * 1e-3, np.full(3, zc)])
        lifted = np.column_stack([tri[keep] * 1e-3, zc + rise[keep]])
        block.add_mesh("entrance", f"chamfer{i}", np.vstack([bottom, lifted]), BIT_WALL | BIT_TOP, "0.75 0.6 0.4 1")
    block.add_floor(z_floor)
    return block


#: mitre limit of the shapely buffers (a sharper corner is bevelled)
MITRE_LIMIT = 10.0
#: triangles smaller than this [mm^2] are left out (MuJoCo refuses meshes of almost no volume)
MIN_TRIANGLE_MM2 = 1e-6


def _triangles(region) -> list[np.ndarray]:
    """Constrained Delaunay triangles (3, 2) [mm] of a shapely (multi)polygon, slivers left out."""
    out = []
    for poly in getattr(region, "geoms", [region]):
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        out += [np.asarray(t.exterior.coords)[:3] for t in shapely.constrained_delaunay_triangles(poly).geoms]
    return [t for t in out if Polygon(t).area > MIN_TRIANGLE_MM2]


@dataclass
class Scene:
    """A compiled scene and what the simulator needs to know about it."""

    assembly: Assembly
    config: SceneConfig
    model: mujoco.MjModel
    xml: str  # the generated MJCF (element stiffness not yet calibrated: see `build_scene`)
    outline_mm: np.ndarray  # sim outline of the peg
    hole_mm: np.ndarray  # hole outline (peg outline offset by the clearance)
    chamfer_mm: float  # chamfer actually used (may be reduced for tight concave corners)
    elements: Elements
    element_geoms: np.ndarray  # geom ids of the elements (same order as `elements`)
    hole_geoms: int
    peg_body: int
    peg_bodies: np.ndarray  # the peg and the element bodies welded to it (their contact is the peg's)
    robot_body: int
    peg_mass_kg: float
    peg_com_to_tip_m: float
    sensor_to_tip_m: float
    z_floor_m: float
    n_substeps: int
    control_period_s: float
    info: dict = field(default_factory=dict)

    @property
    def depth_m(self) -> float:
        return self.assembly.depth_m


def build_scene(asm: Assembly, cfg: SceneConfig | None = None, control_period_s: float = 0.01) -> Scene:
    """Generate, compile and calibrate the MuJoCo scene of an assembly object."""
    cfg = cfg or SceneConfig()
    n_sub = round(control_period_s / cfg.timestep_s)
    if n_sub < 1 or abs(n_sub * cfg.timestep_s - control_period_s) > 1e-9:
        raise SceneError(f"the control period {control_period_s} s is not a whole number of timesteps {cfg.timestep_s} s")
    outline = sim_outline(asm.section, min(cfg.outline_tolerance_mm, OUTLINE_MAX_TOL_FRACTION * asm.section.R_hat_mm))
    big_l_mm = asm.spec.depth_mm
    z_floor = -(big_l_mm + cfg.floor_gap_mm) * 1e-3
    block = build_hole_block(outline, asm.spec.clearance_mm, z_floor, cfg, big_l_mm)
    hole, w_c, half, meshes, parts = block.hole, block.chamfer_mm, block.half_mm, block.meshes, block.parts
    hole_geoms = sum(len(v) for v in parts.values())
    hole_xml = "".join("".join(g) for g in parts.values())

    # peg: mass properties of a steel prism from the tip (z = 0) to the sensor (z = peg length)
    elements = make_elements(outline, asm, cfg)
    # the bodies that carry the elements: the peg's own, then welded children (tip ring, side sectors)
    n_columns = int(elements.column.max()) + 1
    sectors = max(1, min(cfg.contact_sectors, n_columns))
    sector = (elements.column * sectors) // n_columns  # contiguous runs of columns
    in_peg = np.zeros(len(elements.radius), bool)
    children: list[tuple[str, np.ndarray]] = []
    if sectors == 1:
        in_peg |= ~elements.is_tip
    else:
        children += [(f"side{i}", np.flatnonzero(~elements.is_tip & (sector == i))) for i in range(sectors)]
    if cfg.tip_ring_body:
        children.append(("tip", np.flatnonzero(elements.is_tip)))
    else:
        in_peg |= elements.is_tip
    peg_len = (big_l_mm + cfg.peg_extra_length_mm) * 1e-3
    area = Polygon(outline).area * 1e-6
    mass = cfg.peg_density * area * peg_len
    jxx, jyy, jxy = (v * 1e-12 for v in second_moments(outline))
    rho_h = cfg.peg_density * peg_len
    ixx = rho_h * jxx + mass * peg_len**2 / 12
    iyy = rho_h * jyy + mass * peg_len**2 / 12
    izz = rho_h * (jxx + jyy)
    ixy = -rho_h * jxy
    d_imp = cfg.contact_impedance
    elem_xml: list[str] = []
    for k in range(len(elements.radius)):
        ctype = BIT_TOP if elements.is_tip[k] else (BIT_WALL | BIT_TOP)
        # the sphere's frame is turned so that its x axis is the outward normal: MuJoCo's box test
        # before the narrow phase then uses a cube whose outer face is the peg surface
        half_angle = 0.5 * math.atan2(elements.normal[k, 1], elements.normal[k, 0])
        elem_xml.append(
            f'<geom type="sphere" size="{_f(elements.radius[k])}" pos="{_vec(elements.centre[k])}" '
            f'quat="{_f(math.cos(half_angle))} 0 0 {_f(math.sin(half_angle))}" '
            f'contype="{ctype}" conaffinity="0" rgba="0.2 0.4 0.8 1"/>'
        )
    # a body without joints is welded to its parent; the children carry no mass (the peg body has all
    # of it) and have the peg's centre of mass, so that MuJoCo's inverse weight of each (the
    # calibration's w below) is the peg's
    peg_elements_xml = "".join(elem_xml[k] for k in np.flatnonzero(in_peg)) + "".join(
        f'<body name="{name}"><inertial pos="0 0 {_f(peg_len / 2)}" mass="0" diaginertia="0 0 0"/>'
        + "".join(elem_xml[k] for k in mine) + "</body>"
        for name, mine in children
    )
    kt, kr = cfg.robot_stiffness_n_per_m, cfg.robot_stiffness_nm_per_rad
    m_tot = cfg.robot_mass_kg + mass
    i_tot = cfg.robot_inertia_kgm2 + max(ixx, iyy) + mass * (peg_len / 2) ** 2
    ct = 2 * cfg.robot_damping_ratio * math.sqrt(kt * m_tot)
    cr = 2 * cfg.robot_damping_ratio * math.sqrt(kr * i_tot)
    joints = "".join(
        f'<joint name="{n}" type="{t}" axis="{ax}" damping="{_f(dmp)}"/>'
        for n, t, ax, dmp in [
            ("x", "slide", "1 0 0", ct),
            ("y", "slide", "0 1 0", ct),
            ("z", "slide", "0 0 1", ct),
            ("rx", "hinge", "1 0 0", cr),
            ("ry", "hinge", "0 1 0", cr),
            ("rz", "hinge", "0 0 1", cr),
        ]
    )
    acts = "".join(
        f'<intvelocity joint="{n}" kp="{_f(kt if n in "xyz" else kr)}" actrange="{lim}"/>'
        for n, lim in [("x", "-0.2 0.2"), ("y", "-0.2 0.2"), ("z", "-0.2 0.3"), ("rx", "-1 1"), ("ry", "-1 1"), ("rz", "-3.2 3.2")]
    )
    mu = asm.mu
    xml = f"""<mujoco model="peg-in-hole {asm.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(cfg.timestep_s)}" gravity="0 0 -9.81" integrator="implicitfast" cone="elliptic" impratio="{_f(cfg.impratio)}"
          solver="{cfg.solver}" iterations="{cfg.iterations}" tolerance="{_f(cfg.tolerance)}">
  </option>
  <size memory="16M"/>
  <default>
    <geom solimp="{_f(d_imp)} {_f(d_imp)} 0.001 0.5 2" friction="{_f(mu)} 0.005 0.0001" condim="3" priority="1"/>
  </default>
  <asset>
    {''.join(meshes)}
  </asset>
  <worldbody>
    {hole_xml}
    <body name="robot" pos="0 0 0" gravcomp="1">
      {joints}
      <inertial pos="0 0 0" mass="{_f(cfg.robot_mass_kg)}" diaginertia="{_vec([cfg.robot_inertia_kgm2] * 3)}"/>
      <body name="peg" pos="0 0 0">
        <inertial pos="0 0 {_f(peg_len / 2)}" mass="{_f(mass)}" fullinertia="{_vec([ixx, iyy, izz, ixy, 0, 0])}"/>
        <site name="sensor" pos="0 0 {_f(peg_len)}" size="0.002"/>
        {peg_elements_xml}
      </body>
    </body>
  </worldbody>
  <actuator>{acts}</actuator>
  <sensor><force name="force" site="sensor"/><torque name="torque" site="sensor"/></sensor>
</mujoco>
"""
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:  # pragma: no cover - a bug in the generator, not the user's input
        raise SceneError(f"MuJoCo refused the generated scene: {exc}") from None
    peg = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "peg")
    robot = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "robot")
    peg_bodies = np.array([peg] + [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name, _ in children])
    geom_ids = np.empty(len(elements.radius), dtype=int)  # in the order of `elements`
    for body, mine in zip(peg_bodies, [np.flatnonzero(in_peg)] + [m for _, m in children]):
        geom_ids[mine] = model.body_geomadr[body] + np.arange(len(mine))  # a body's geoms, in the order written
    # calibrate: force per metre of penetration = stiffness / ((1 - d) * w), w of the element's body
    w = float(model.body_invweight0[peg, 0])
    scale = (1.0 - d_imp) * model.body_invweight0[model.geom_bodyid[geom_ids], 0]
    model.geom_solref[geom_ids, 0] = -elements.stiffness * scale
    model.geom_solref[geom_ids, 1] = -elements.stiffness * cfg.contact_damping_s * scale
    return Scene(
        assembly=asm,
        config=cfg,
        model=model,
        xml=xml,
        outline_mm=outline,
        hole_mm=hole,
        chamfer_mm=w_c,
        elements=elements,
        element_geoms=geom_ids,
        hole_geoms=hole_geoms,
        peg_body=peg,
        peg_bodies=peg_bodies,
        robot_body=robot,
        peg_mass_kg=mass,
        peg_com_to_tip_m=peg_len / 2,
        sensor_to_tip_m=peg_len,
        z_floor_m=z_floor,
        n_substeps=n_sub,
        control_period_s=control_period_s,
        info={
            "outline_vertices": len(outline),
            "elements_side": int((~elements.is_tip).sum()),
            "elements_tip": int(elements.is_tip.sum()),
            "hole_geoms": hole_geoms,
            "hole_construction": block.construction,
            "block_half_mm": half,
            "invweight": w,
            "element_bodies": len(peg_bodies),
        },
    )
