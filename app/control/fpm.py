"""Force-pose mapping (eq. 6) on an elastic foundation, and the shape scales of eq. 13-14.

Contact model (method.md section 2): a boundary element with outward unit normal n at height
s in [-l/2, l/2] on the peg axis is displaced laterally by

    u(s) = (d_x + s*beta - gamma*y,  d_y - s*alpha + gamma*x)

and pressed into the wall with the interference delta = max(0, n.u - c) (c: clearance). The wall
pushes back with pressure k*delta along -n and friction mu*k*delta along +Z (the peg moves down
the hole, friction resists it). Integrating over arc length and height gives the contact wrench on
the peg about the origin of {A} (on the axis at mid-insertion):

    F = sum  k*delta*dA * (-n_x, -n_y, mu)        M = sum  r x f,  r = (x, y, s)

Tangential (static) friction tau is left out, as the paper's note 2 allows for F_x, F_y, F_z; so
M_z here is the normal-pressure part only.

Everything is vectorised over a batch of states: `wrench(assembly, P)` with P of shape (B, 6).

Shape scales are the zero-clearance, small-displacement limit, averaged over the two signs of each
displacement (note 2 of eq. 14). For a polygon they are closed-form sums over edges:

    s_x = (1/2R) sum_e len_e n_x^2          s_y = (1/2R) sum_e len_e n_y^2
    s_z = (1/2R) sum_e len_e (max(n_x, 0) + max(n_y, 0))
    s_alpha = s_y,  s_beta = s_x

and plant gains (the E[dF_i/dp_i] at l = L of eq. 13, as positive stiffnesses) are
k R L s_{x,y}, mu k R L s_z and k R (L^3/12) s_{alpha,beta}.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.control.geometry import Assembly, ResolvedSection

COMPONENTS = ("x", "y", "z", "alpha", "beta")
DIMENSIONS = ("x", "y", "z", "alpha", "beta", "gamma")


@dataclass(frozen=True)
class ShapeScales:
    x: float
    y: float
    z: float
    alpha: float
    beta: float

    def as_dict(self) -> dict[str, float]:
        return {c: getattr(self, c) for c in COMPONENTS}


def shape_scales(section: ResolvedSection) -> ShapeScales:
    """Closed-form shape scales of a polygonal outline (sums over edges)."""
    _, n, length = section.edges()
    two_r = 2.0 * section.R_hat_mm
    sx = float(np.dot(length, n[:, 0] ** 2) / two_r)
    sy = float(np.dot(length, n[:, 1] ** 2) / two_r)
    sz = float(np.dot(length, np.maximum(n[:, 0], 0.0) + np.maximum(n[:, 1], 0.0)) / two_r)
    return ShapeScales(x=sx, y=sy, z=sz, alpha=sy, beta=sx)


def shape_scales_loop(section: ResolvedSection) -> ShapeScales:
    """The same sums as a plain Python loop over edges: the benchmark's baseline, and a cross-check."""
    v = section.vertices_mm.tolist()
    sx = sy = sz = 0.0
    for i in range(len(v)):
        (ax, ay), (bx, by) = v[i], v[(i + 1) % len(v)]
        dx, dy = bx - ax, by - ay
        ln = (dx * dx + dy * dy) ** 0.5
        nx, ny = dy / ln, -dx / ln
        sx += ln * nx * nx
        sy += ln * ny * ny
        sz += ln * (max(nx, 0.0) + max(ny, 0.0))
    two_r = 2.0 * section.R_hat_mm
    return ShapeScales(x=sx / two_r, y=sy / two_r, z=sz / two_r, alpha=sy / two_r, beta=sx / two_r)


def plant_gains(assembly: Assembly) -> dict[str, float]:
    """E[dF_i/dp_i] at l = L from the shape scales: N/m for x, y, z; N m/rad for alpha, beta."""
    s = shape_scales(assembly.section)
    k, r, big_l = assembly.k, assembly.section.R_hat_mm * 1e-3, assembly.depth_m
    force = k * r * big_l
    moment = k * r * big_l**3 / 12.0
    return {
        "x": force * s.x,
        "y": force * s.y,
        "z": assembly.mu * force * s.z,
        "alpha": moment * s.alpha,
        "beta": moment * s.beta,
    }


@dataclass(frozen=True)
class ContactMesh:
    """Boundary elements of the side surface: positions (N,2) m, normals (N,2), arc lengths (N,) m."""

    xy: np.ndarray
    normal: np.ndarray
    length: np.ndarray

    @classmethod
    def from_section(cls, section: ResolvedSection, max_element_mm: float | None = None) -> "ContactMesh":
        """Split each edge into pieces no longer than `max_element_mm` (default: no split)."""
        a = section.vertices_mm
        b = np.roll(a, -1, axis=0)
        _, normal, length = section.edges()
        pieces = np.ones(len(a), dtype=int)
        if max_element_mm:
            pieces = np.maximum(1, np.ceil(length / max_element_mm).astype(int))
        idx = np.repeat(np.arange(len(a)), pieces)
        # fraction along the edge of each piece's midpoint
        starts = np.concatenate([[0], np.cumsum(pieces)[:-1]])
        frac = (np.arange(idx.size) - np.repeat(starts, pieces) + 0.5) / np.repeat(pieces, pieces)
        xy = a[idx] + (b[idx] - a[idx]) * frac[:, None]
        return cls(xy=xy * 1e-3, normal=normal[idx], length=(length / pieces)[idx] * 1e-3)


def wrench(
    assembly: Assembly,
    p: np.ndarray,
    *,
    clearance_m: float | None = None,
    mesh: ContactMesh | None = None,
    heights: int = 64,
) -> np.ndarray:
    """Contact wrench on the peg in {A}, [F_x, F_y, F_z, M_x, M_y, M_z] (N, N m), for state(s) p.

    p: (6,) or (B, 6) = [d_x, d_y, l, alpha, beta, gamma] in m and rad. The inserted length l is
    clipped to [0, L]. `heights` midpoint cells discretise s over [-l/2, l/2].
    """
    p = np.atleast_2d(np.asarray(p, dtype=float))
    mesh = mesh or ContactMesh.from_section(assembly.section)
    c = assembly.clearance_m if clearance_m is None else clearance_m
    k, mu = assembly.k, assembly.mu
    dx, dy, l, al, be, ga = (p[:, i, None, None] for i in range(6))  # (B, 1, 1)
    l = np.clip(l, 0.0, assembly.depth_m)
    t = (np.arange(heights) + 0.5) / heights - 0.5  # (M,) in [-1/2, 1/2]
    s = l * t[None, None, :]  # (B, 1, M)
    ds = l / heights  # (B, 1, 1)
    x, y = mesh.xy[None, :, 0, None], mesh.xy[None, :, 1, None]  # (1, N, 1)
    nx, ny = mesh.normal[None, :, 0, None], mesh.normal[None, :, 1, None]
    ux = dx + s * be - ga * y
    uy = dy - s * al + ga * x
    delta = np.maximum(nx * ux + ny * uy - c, 0.0)  # (B, N, M)
    f = k * delta * (mesh.length[None, :, None] * ds)  # normal force of each element
    fx, fy, fz = -f * nx, -f * ny, mu * f
    out = np.empty((p.shape[0], 6))
    out[:, 0] = fx.sum(axis=(1, 2))
    out[:, 1] = fy.sum(axis=(1, 2))
    out[:, 2] = fz.sum(axis=(1, 2))
    out[:, 3] = (y * fz - s * fy).sum(axis=(1, 2))
    out[:, 4] = (s * fx - x * fz).sum(axis=(1, 2))
    out[:, 5] = (x * fy - y * fx).sum(axis=(1, 2))
    return out


def jacobian(assembly: Assembly, p: np.ndarray, *, eps: np.ndarray | None = None, **kw) -> np.ndarray:
    """dF/dp (6 x 6) at state p by central differences, all 12 states in one vectorised call."""
    p = np.asarray(p, dtype=float)
    if eps is None:
        eps = np.array([1e-6, 1e-6, 1e-6, 1e-5, 1e-5, 1e-5])
    batch = np.concatenate([p + np.diag(eps), p - np.diag(eps)])
    w = wrench(assembly, batch, **kw)
    return ((w[:6] - w[6:]) / (2 * eps[:, None])).T


def jacobian_loop(assembly: Assembly, p: np.ndarray, *, heights: int = 64) -> np.ndarray:
    """`jacobian` with the wrench integrated by a pure-Python double loop: the benchmark baseline."""
    mesh = ContactMesh.from_section(assembly.section)
    eps = [1e-6, 1e-6, 1e-6, 1e-5, 1e-5, 1e-5]
    k, mu, c = assembly.k, assembly.mu, assembly.clearance_m
    xy, nn, ln = mesh.xy.tolist(), mesh.normal.tolist(), mesh.length.tolist()

    def one(q: list[float]) -> list[float]:
        dx, dy, l, al, be, ga = q
        l = min(max(l, 0.0), assembly.depth_m)
        acc = [0.0] * 6
        for (x, y), (nx, ny), le in zip(xy, nn, ln):
            for m in range(heights):
                s = l * ((m + 0.5) / heights - 0.5)
                d = nx * (dx + s * be - ga * y) + ny * (dy - s * al + ga * x) - c
                if d <= 0:
                    continue
                f = k * d * le * l / heights
                fx, fy, fz = -f * nx, -f * ny, mu * f
                acc[0] += fx
                acc[1] += fy
                acc[2] += fz
                acc[3] += y * fz - s * fy
                acc[4] += s * fx - x * fz
                acc[5] += x * fy - y * fx
        return acc

    jac = np.empty((6, 6))
    for j in range(6):
        hi, lo = list(p), list(p)
        hi[j] += eps[j]
        lo[j] -= eps[j]
        jac[:, j] = (np.array(one(hi)) - np.array(one(lo))) / (2 * eps[j])
    return jac


def numerical_shape_scales(assembly: Assembly, *, max_element_mm: float | None = None, heights: int = 64) -> ShapeScales:
    """Shape scales from the integral itself: finite differences of `wrench` at zero clearance, l = L.

    The test suite shows that this converges to the closed form of `shape_scales`.
    """
    mesh = ContactMesh.from_section(assembly.section, max_element_mm)
    big_l, r = assembly.depth_m, assembly.section.R_hat_mm * 1e-3
    d, a = 1e-6, 1e-5
    states = []
    for sign in (1.0, -1.0):
        states += [[sign * d, 0, big_l, 0, 0, 0], [0, sign * d, big_l, 0, 0, 0], [0, 0, big_l, sign * a, 0, 0],
                   [0, 0, big_l, 0, sign * a, 0]]
    w = wrench(assembly, np.array(states), clearance_m=0.0, mesh=mesh, heights=heights)
    plus, minus = w[:4], w[4:]
    k = assembly.k
    force, moment = k * r * big_l, k * r * big_l**3 / 12
    # E over signs of dF/dp, as positive stiffness (restoring forces have the opposite sign)
    sx = (-plus[0, 0] + minus[0, 0]) / (2 * d) / force
    sy = (-plus[1, 1] + minus[1, 1]) / (2 * d) / force
    sz = (plus[0, 2] + minus[0, 2] + plus[1, 2] + minus[1, 2]) / (4 * d) / (assembly.mu * force) if assembly.mu else float("nan")
    sal = (-plus[2, 3] + minus[2, 3]) / (2 * a) / moment
    sbe = (-plus[3, 4] + minus[3, 4]) / (2 * a) / moment
    return ShapeScales(x=float(sx), y=float(sy), z=float(sz), alpha=float(sal), beta=float(sbe))
