"""Regions of the workspace: polygons as unions of convex pieces in halfspace form.

A region R is a simple polygon P (at time 0) that translates with a constant velocity v:

    R(t) = P + v t = { p + v t : p in P }.

P is stored as a union of convex pieces P = C_1 u ... u C_q, each in halfspace form

    C_j = { p in R^2 : H_j p <= k_j },   H_j (m_j x 2) with unit outward normals as rows,

so that at time t the pieces are { p : H_j p <= k_j + H_j v t } (same normals, shifted offsets).
Because the rows of H_j are unit vectors, k_j - H_j p is the vector of (signed) distances from p
to the lines of the edges of C_j; the MILP encoder relies on this (margins in metres).

A non-convex polygon is split with shapely's constrained Delaunay triangulation, then adjacent
pieces are merged greedily while their union stays convex (Hertel-Mehlhorn), which gives at most
four times the minimum number of convex pieces.

Sampled positions are labelled here too: ``labels`` (inside, boundary included, with a tolerance
of ``BOUNDARY_TOL`` metres) and ``margins`` (signed distance, >= 0 inside), the inputs of the MTL
monitor, for sample t at time t * dt.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from numbers import Real

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import LinearRing, Polygon
from shapely.geometry.polygon import orient
from shapely.validation import explain_validity

__all__ = [
    "BOUNDARY_TOL",
    "ConvexPiece",
    "Region",
    "RegionError",
    "convex_decomposition",
    "labels",
    "margins",
]

#: Points within this distance (metres) of a region count as inside it (boundary included).
BOUNDARY_TOL = 1e-7

# Relative tolerance used to decide convexity (area of a polygon vs. area of its hull) and to
# drop collinear vertices (cross product of the adjacent edges vs. their lengths).
_REL_TOL = 1e-9


class RegionError(ValueError):
    """An invalid region definition.

    ``field`` names the offending part of the region (``"polygon"`` or ``"velocity"``) so that a
    caller can report a precise key (e.g. ``regions.B.polygon``).
    """

    def __init__(self, message: str, field: str = "polygon") -> None:
        super().__init__(message)
        self.message = message
        self.field = field


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class ConvexPiece:
    """A convex polygon { p : H p <= k } with unit outward normals as the rows of H.

    ``H`` has shape (m, 2), ``k`` shape (m,); one row per edge, in counter-clockwise order
    (from ``from_vertices``: starting with the edge leaving the vertex of least x, then y).
    Arrays are stored read-only. Equality compares the arrays; pieces are hashable.
    """

    H: np.ndarray
    k: np.ndarray

    def __post_init__(self) -> None:
        H = _readonly(np.asarray(self.H, dtype=float) + 0.0)  # + 0.0 turns -0.0 into 0.0
        k = _readonly(np.asarray(self.k, dtype=float) + 0.0)
        if H.ndim != 2 or H.shape[1] != 2 or k.shape != (H.shape[0],) or H.shape[0] < 3:
            raise ValueError(f"ConvexPiece needs H (m, 2) and k (m,) with m >= 3, got {H.shape}, {k.shape}")
        if not (np.all(np.isfinite(H)) and np.all(np.isfinite(k))):
            raise ValueError("ConvexPiece H and k must be finite")
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "k", k)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ConvexPiece):
            return NotImplemented
        return np.array_equal(self.H, other.H) and np.array_equal(self.k, other.k)

    def __hash__(self) -> int:
        return hash((self.H.tobytes(), self.k.tobytes()))

    @classmethod
    def from_vertices(cls, vertices: np.ndarray | Sequence[Sequence[float]]) -> ConvexPiece:
        """Halfspace form of a convex polygon given by its vertices (either orientation).

        Repeated and collinear vertices are removed first. For counter-clockwise vertices v_i,
        edge i goes from v_i to v_{i+1} = v_i + d_i and its outward normal is
        n_i = (d_i.y, -d_i.x) / |d_i|, with offset k_i = n_i . v_i.
        """
        V = _clean_ring(np.asarray(vertices, dtype=float))
        if len(V) < 3:
            raise ValueError("a convex piece needs at least 3 non-collinear vertices")
        if _ring_area(V) < 0:
            V = V[::-1]
        # canonical order: start at the lexicographically smallest vertex (x, then y)
        V = np.roll(V, -int(np.lexsort((V[:, 1], V[:, 0]))[0]), axis=0)
        D = np.roll(V, -1, axis=0) - V
        N = np.column_stack([D[:, 1], -D[:, 0]])
        N /= np.linalg.norm(N, axis=1, keepdims=True)
        return cls(N, np.einsum("ij,ij->i", N, V))

    @property
    def vertices(self) -> np.ndarray:
        """Counter-clockwise vertices (m, 2): vertex i is the intersection of edges i-1 and i."""
        H, k = self.H, self.k
        Hp, kp = np.roll(H, 1, axis=0), np.roll(k, 1)
        det = Hp[:, 0] * H[:, 1] - Hp[:, 1] * H[:, 0]
        x = (kp * H[:, 1] - k * Hp[:, 1]) / det
        y = (Hp[:, 0] * k - H[:, 0] * kp) / det
        return np.column_stack([x, y])

    def polygon(self) -> Polygon:
        """The piece as a shapely Polygon."""
        return Polygon(self.vertices)

    def translated(self, offset: np.ndarray | Sequence[float]) -> ConvexPiece:
        """The piece moved by ``offset``: { p + offset : H p <= k } = { q : H q <= k + H offset }."""
        return ConvexPiece(self.H, self.k + self.H @ np.asarray(offset, dtype=float))

    def contains(self, points: np.ndarray, tol: float = BOUNDARY_TOL) -> np.ndarray:
        """Whether each point (n, 2) satisfies H p <= k + tol (boundary included)."""
        P = np.atleast_2d(np.asarray(points, dtype=float))
        return np.all(P @ self.H.T <= self.k + tol, axis=1)


def _ring_area(V: np.ndarray) -> float:
    """Signed (shoelace) area of the ring V (n, 2): positive when counter-clockwise."""
    x, y = V[:, 0], V[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _clean_ring(V: np.ndarray) -> np.ndarray:
    """Drop a closing vertex, repeated consecutive vertices and collinear (straight-angle) vertices."""
    V = np.asarray(V, dtype=float).reshape(-1, 2)
    if len(V) > 1 and np.array_equal(V[0], V[-1]):
        V = V[:-1]
    changed = True
    while changed and len(V) >= 3:
        changed = False
        prev, nxt = np.roll(V, 1, axis=0), np.roll(V, -1, axis=0)
        a, b = V - prev, nxt - V
        la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        scale = max(float(np.max(np.abs(V))), 1.0)
        repeated = la <= _REL_TOL * scale
        cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        dot = np.einsum("ij,ij->i", a, b)
        straight = (np.abs(cross) <= _REL_TOL * la * lb) & (dot > 0)
        drop = repeated | straight
        if np.any(drop):
            # drop one vertex at a time so that neighbours are re-examined
            V = np.delete(V, int(np.flatnonzero(drop)[0]), axis=0)
            changed = True
    return V


def _is_convex(poly: Polygon) -> bool:
    if len(poly.interiors) > 0:
        return False
    hull_area = poly.convex_hull.area
    return hull_area - poly.area <= _REL_TOL * max(hull_area, 1e-300)


def _reflex_count(poly: Polygon) -> int:
    """Number of reflex (interior angle > 180 degrees) vertices of the exterior ring."""
    V = _clean_ring(np.asarray(orient(poly, 1.0).exterior.coords))
    a = V - np.roll(V, 1, axis=0)
    b = np.roll(V, -1, axis=0) - V
    return int(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0] < 0))


def convex_decomposition(poly: Polygon, max_states: int = 500) -> tuple[ConvexPiece, ...]:
    """Split a valid polygon into few convex pieces whose union is the polygon.

    One piece when the polygon is convex. Otherwise the constrained Delaunay triangulation
    (shapely >= 2.1) is merged: two groups of triangles sharing an edge may be replaced by their
    union whenever it is convex (Hertel-Mehlhorn). Instead of stopping at the first greedy
    sequence of merges, a depth-first search over merge sequences (at most ``max_states``
    partitions, greedy order first) keeps the partition with the fewest pieces; it stops early
    when it reaches the lower bound ceil(r / 2) + 1 for r reflex vertices (each diagonal resolves
    at most two reflex vertices). Greedy alone is within four times the optimum.
    """
    if _is_convex(poly):  # the hull, so that a vertex reflex within the tolerance is dropped
        return (ConvexPiece.from_vertices(np.asarray(poly.convex_hull.exterior.coords)),)
    if not hasattr(shapely, "constrained_delaunay_triangles"):  # pragma: no cover - old shapely
        raise RegionError("non-convex regions need shapely >= 2.1 (constrained_delaunay_triangles)")
    tris = [t for t in shapely.get_parts(shapely.constrained_delaunay_triangles(poly)) if t.area > 0]
    n = len(tris)
    shared: dict[tuple[int, int], float] = {}
    for i in range(n):
        for j in range(i + 1, n):
            length = tris[i].boundary.intersection(tris[j].boundary).length
            if length > 0:
                shared[(i, j)] = length
    areas = [t.area for t in tris]
    corners = [np.asarray(t.exterior.coords)[:-1] for t in tris]
    convex_cache: dict[frozenset[int], bool] = {}

    def convex(group: frozenset[int]) -> bool:
        # the triangles have disjoint interiors and the group is connected, so their union is
        # convex iff its area (the sum of theirs) equals the area of the hull of their corners
        if group not in convex_cache:
            hull = shapely.MultiPoint(np.vstack([corners[i] for i in group])).convex_hull.area
            convex_cache[group] = hull - sum(areas[i] for i in group) <= _REL_TOL * hull
        return convex_cache[group]

    def merges(state: frozenset[frozenset[int]]) -> list[frozenset[frozenset[int]]]:
        groups = sorted(state, key=min)
        options: list[tuple[float, frozenset[frozenset[int]]]] = []
        for a in range(len(groups)):
            for b in range(a + 1, len(groups)):
                g, h = groups[a], groups[b]
                length = sum(shared.get((min(i, j), max(i, j)), 0.0) for i in g for j in h)
                if length > 0 and convex(g | h):
                    options.append((length, (state - {g, h}) | {g | h}))
        options.sort(key=lambda o: -o[0])
        return [s for _, s in options]

    bound = math.ceil(_reflex_count(poly) / 2) + 1 if len(poly.interiors) == 0 else 1
    start = frozenset(frozenset([i]) for i in range(n))
    best = start  # plain greedy Hertel-Mehlhorn first: always merge along the longest shared edge
    while children := merges(best):
        best = children[0]
    seen: set[frozenset[frozenset[int]]] = set()
    stack = [start]
    while stack and len(seen) < max_states and len(best) > bound:
        state = stack.pop()
        if state in seen:
            continue
        seen.add(state)
        children = merges(state)
        if not children and len(state) < len(best):
            best = state
        stack.extend(reversed(children))  # greedy (longest shared edge) child explored first
    pieces = [shapely.MultiPoint(np.vstack([corners[i] for i in g])).convex_hull for g in sorted(best, key=min)]
    return tuple(ConvexPiece.from_vertices(np.asarray(p.exterior.coords)) for p in pieces)


def _as_point(value: object) -> tuple[float, float] | None:
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        return None
    items = list(value)
    if len(items) != 2 or not all(isinstance(c, Real) and not isinstance(c, bool) for c in items):
        return None
    return float(items[0]), float(items[1])


def _fmt(x: float) -> str:
    return f"{x:.6g}"


class Region:
    """A named polygon translating with constant velocity.

    Attributes: ``name``; ``polygon`` (shapely Polygon at t = 0, exterior counter-clockwise);
    ``velocity`` (read-only array (2,), zeros when static); ``pieces`` (convex decomposition of
    ``polygon``, tuple of ConvexPiece).
    """

    def __init__(self, name: str, polygon: Polygon, velocity: Sequence[float] | np.ndarray | None = None) -> None:
        if not isinstance(polygon, Polygon) or polygon.is_empty:
            raise RegionError("region needs a non-empty shapely Polygon")
        if not polygon.is_valid:
            raise RegionError(f"polygon is invalid: {explain_validity(polygon)}")
        if polygon.area <= 0:
            raise RegionError("polygon has zero area")
        v = np.zeros(2) if velocity is None else np.asarray(velocity, dtype=float).reshape(-1)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise RegionError("velocity must be two finite numbers [vx, vy] (m/s)", field="velocity")
        self.name = str(name)
        self.polygon: Polygon = orient(polygon, sign=1.0)
        self.velocity: np.ndarray = _readonly(v)
        self.pieces: tuple[ConvexPiece, ...] = convex_decomposition(self.polygon)
        self._boundary = self.polygon.boundary
        shapely.prepare(self.polygon)
        shapely.prepare(self._boundary)

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_coords(
        cls,
        name: str,
        coords: object,
        velocity: object = None,
    ) -> Region:
        """Build a region from a list of [x, y] vertices (and an optional [vx, vy] velocity).

        Checks: a list of at least 3 distinct [x, y] pairs of finite numbers, a simple ring (no
        self-intersection), non-zero area. A repeated closing vertex is accepted. FORMAT.md asks
        for counter-clockwise vertices; clockwise vertices are accepted too and reoriented, since
        the orientation carries no information for a simple polygon. Raises RegionError.
        """
        if isinstance(coords, (str, bytes, Mapping)) or not isinstance(coords, Iterable):
            raise RegionError(f"polygon must be a list of [x, y] vertices, got {type(coords).__name__}")
        pts: list[tuple[float, float]] = []
        for i, c in enumerate(coords):
            p = _as_point(c)
            if p is None:
                raise RegionError(f"vertex {i} must be a pair of numbers [x, y], got {c!r}")
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                raise RegionError(f"vertex {i} must be finite, got {c!r}")
            pts.append(p)
        if len(pts) > 1 and pts[0] == pts[-1]:
            pts = pts[:-1]
        # repeated consecutive vertices carry no shape: drop them
        dedup = [p for i, p in enumerate(pts) if i == 0 or p != pts[i - 1]]
        if len(dedup) > 1 and dedup[0] == dedup[-1]:
            dedup = dedup[:-1]
        if len(set(dedup)) < 3:
            raise RegionError(f"polygon needs at least 3 distinct vertices, got {len(set(dedup))}")
        V = np.asarray(dedup)
        if shapely.MultiPoint(V).convex_hull.area <= _REL_TOL * max(float(np.max(np.abs(V))), 1.0) ** 2:
            raise RegionError("polygon has zero area (its vertices are collinear)")
        ring = LinearRing(V)
        poly = Polygon(ring)
        if not ring.is_simple or not poly.is_valid:
            reason = explain_validity(poly) if not poly.is_valid else "Self-intersection"
            m = re.search(r"\[\s*([-+0-9.eE]+)\s+([-+0-9.eE]+)\s*\]", reason)
            where = f" at ({_fmt(float(m.group(1)))}, {_fmt(float(m.group(2)))})" if m else ""
            if "self-intersection" in reason.lower() or not ring.is_simple:
                raise RegionError(f"polygon is self-intersecting{where}; "
                                  "list the vertices in order around the boundary")
            raise RegionError(f"polygon is invalid: {reason}")
        if velocity is not None:
            v = _as_point(velocity)
            if v is None or not (math.isfinite(v[0]) and math.isfinite(v[1])):
                raise RegionError(f"velocity must be [vx, vy] with finite numbers (m/s), got {velocity!r}",
                                  field="velocity")
            velocity = v
        return cls(name, poly, velocity)

    # ----------------------------------------------------------------- properties
    @property
    def is_moving(self) -> bool:
        """True when the velocity is not zero."""
        return bool(np.any(self.velocity != 0.0))

    @property
    def is_convex(self) -> bool:
        """True when the polygon is convex (then ``pieces`` has one element)."""
        return len(self.pieces) == 1

    def __repr__(self) -> str:
        v = f", velocity={self.velocity.tolist()}" if self.is_moving else ""
        return f"Region({self.name!r}, {len(self.pieces)} piece(s), area={self.polygon.area:.6g}{v})"

    # ----------------------------------------------------------------- time
    def offset_at(self, t: float) -> np.ndarray:
        """Translation velocity * t of the region at time t (seconds)."""
        return self.velocity * float(t)

    def polygon_at(self, t: float) -> Polygon:
        """The polygon at time t (seconds): translated by velocity * t."""
        if not self.is_moving:
            return self.polygon
        dx, dy = self.offset_at(t)
        return affinity.translate(self.polygon, xoff=dx, yoff=dy)

    def pieces_at(self, t: float) -> tuple[ConvexPiece, ...]:
        """The convex pieces at time t: same H, offsets k + H (velocity * t)."""
        if not self.is_moving:
            return self.pieces
        off = self.offset_at(t)
        return tuple(p.translated(off) for p in self.pieces)

    # ----------------------------------------------------------------- sampling
    def _to_body(self, positions: np.ndarray, times: np.ndarray | float) -> np.ndarray:
        """Positions moved back to the t = 0 frame of the region: p - velocity * t."""
        P = np.asarray(positions, dtype=float)
        if P.ndim == 1:
            P = P.reshape(1, 2)
        if P.ndim != 2 or P.shape[1] != 2:
            raise ValueError(f"positions must have shape (n, 2), got {np.shape(positions)}")
        T = np.broadcast_to(np.asarray(times, dtype=float), (P.shape[0],))
        return P - T[:, None] * self.velocity[None, :]

    def contains(self, positions: np.ndarray, times: np.ndarray | float) -> np.ndarray:
        """Whether position i lies in the region at time times[i] (boundary included).

        A point counts as inside when its distance to the polygon is at most BOUNDARY_TOL.
        ``times`` may be a scalar. Returns bool array (n,).
        """
        Q = self._to_body(positions, times)
        x0, y0, x1, y1 = self.polygon.bounds
        tol = BOUNDARY_TOL
        # only the points in the polygon's bounding box (grown by the tolerance) are asked of shapely
        cand = (Q[:, 0] >= x0 - tol) & (Q[:, 0] <= x1 + tol) & (Q[:, 1] >= y0 - tol) & (Q[:, 1] <= y1 + tol)
        inside = np.zeros(Q.shape[0], dtype=bool)
        if np.any(cand):
            C = Q[cand]
            hit = shapely.intersects_xy(self.polygon, C[:, 0], C[:, 1])
            if not np.all(hit):
                hit = np.asarray(hit, dtype=bool).copy()
                hit[~hit] = shapely.distance(self._boundary, shapely.points(C[~hit])) <= tol
            inside[cand] = hit
        return inside

    def signed_distance(self, positions: np.ndarray, times: np.ndarray | float) -> np.ndarray:
        """Signed distance (metres) of position i to the region at time times[i].

        d = +dist(p, boundary) inside, d = -dist(p, polygon) outside; points outside within
        BOUNDARY_TOL get 0, so that ``signed_distance >= 0`` agrees with ``contains``.
        """
        Q = self._to_body(positions, times)
        d = shapely.distance(self._boundary, shapely.points(Q))
        inside = shapely.intersects_xy(self.polygon, Q[:, 0], Q[:, 1])
        out = np.where(inside, d, -d)
        out[(~inside) & (d <= BOUNDARY_TOL)] = 0.0
        return out.astype(float)


def _sample_times(positions: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(positions, dtype=float)
    if P.ndim != 2 or P.shape[1] != 2:
        raise ValueError(f"positions must have shape (N + 1, 2), got {P.shape}")
    if not (isinstance(dt, Real) and dt > 0):
        raise ValueError(f"dt must be a positive number, got {dt!r}")
    return P, np.arange(P.shape[0], dtype=float) * float(dt)


def labels(regions: Mapping[str, Region], positions: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Atomic propositions of a sampled trajectory: name -> bool array (N + 1,).

    labels[name][t] is True iff positions[t] lies in region ``name`` at time t * dt (boundary
    included, tolerance BOUNDARY_TOL).
    """
    P, T = _sample_times(positions, dt)
    return {name: r.contains(P, T) for name, r in regions.items()}


def margins(regions: Mapping[str, Region], positions: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Signed distances of a sampled trajectory: name -> float array (N + 1,), >= 0 inside.

    margins[name][t] = Region.signed_distance(positions[t], t * dt), in metres.
    """
    P, T = _sample_times(positions, dt)
    return {name: r.signed_distance(P, T) for name, r in regions.items()}
