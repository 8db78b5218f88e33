"""The order of the tasks, decided on obstacle-aware travel distances before any trajectory.

A mission of K dwell tasks asks the full MILP to choose among K! orders at once; a route
solver does that part in milliseconds when the travel costs are known. This module gives

- :class:`VisibilityGraph`: the shortest paths in the plane around the static obstacles
  (each grown by a clearance c), inside the workspace shrunk by c. Its nodes are the
  corners of the grown obstacles (mitred, grown by c + 2 delta) and the query points; an
  edge joins two nodes whose segment misses every obstacle grown by c + delta and stays in
  the shrunk workspace; the distances are Dijkstra's (``scipy.sparse.csgraph``). A shortest
  path between two points of the free space is a polyline through such corners, so the
  graph's distance is the length of the shortest path with clearance about c (an upper
  bound of the true clearance-c distance by at most the corners' mitre, a lower bound of
  nothing else: it ignores the dynamics).
- :func:`task_order`: the order of the tasks as a route from the start to the end point
  (OR-Tools' routing solver, guided local search within a time limit): minimise the total
  travel distance d(start, t1) + d(t1, t2) + ... + d(tK, end), subject to the precedence
  pairs (i before j: ``!T_j U T_i`` of the specification) and the deadlines (a task
  ``F[a,b] phi`` must start by b, at the cruise speed, with the dwells on the way).
- :func:`route_of`: the tasks of a specification, their target points, the precedences, the
  deadlines and the obstacles it avoids, and the route through them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from ortools.constraint_solver import pywrapcp, routing_enums_pb2
from scipy.sparse.csgraph import shortest_path
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import polylabel

from encoders.mtl import atoms
from encoders.mtl.nnf import to_nnf
from encoders.mtl.syntax import Always, And, Atom, Eventually, Formula, Not, Until
from encoders.regions import Region

__all__ = ["VisibilityGraph", "TaskRoute", "task_order", "route_of", "avoided_regions", "precedences",
           "target_point", "nearest_target"]

#: metres between a corner node and the obstacle's clearance boundary (see the module docstring)
DELTA = 1e-3
#: route cost unit: the routing solver wants integers (1 mm)
UNIT = 1e-3


class VisibilityGraph:
    """Shortest paths around ``obstacles`` (polygons) grown by ``clearance`` inside ``workspace``
    (a polygon, or None for the plane) shrunk by it: see the module docstring."""

    def __init__(self, obstacles: Sequence[Polygon], workspace: Polygon | None, clearance: float) -> None:
        c = max(float(clearance), 0.0)
        grown = [o.buffer(c + 2 * DELTA, join_style="mitre", mitre_limit=4.0) for o in obstacles]
        self.blocked = shapely.union_all([o.buffer(c + DELTA, join_style="mitre", mitre_limit=4.0)
                                          for o in obstacles]) if obstacles else None
        self.free = workspace.buffer(-c, join_style="mitre") if workspace is not None else None
        if self.blocked is not None:
            shapely.prepare(self.blocked)
        if self.free is not None:
            shapely.prepare(self.free)
        corners = [np.asarray(g.exterior.coords[:-1]) for g in grown if isinstance(g, Polygon)]
        pts = np.vstack(corners) if corners else np.zeros((0, 2))
        self.corners = np.array([p for p in pts if self._open(Point(p))]).reshape(-1, 2)
        n = len(self.corners)
        self._corner_dist = np.full((n, n), np.inf)
        for i in range(n):
            self._corner_dist[i, i] = 0.0
            for j in range(i + 1, n):
                if self.visible(self.corners[i], self.corners[j]):
                    self._corner_dist[i, j] = self._corner_dist[j, i] = float(np.linalg.norm(self.corners[i] -
                                                                                              self.corners[j]))

    def _open(self, p: Point) -> bool:
        return (self.blocked is None or not self.blocked.intersects(p)) and (self.free is None or
                                                                             self.free.covers(p))

    def visible(self, a: np.ndarray, b: np.ndarray) -> bool:
        """True when the segment a-b misses the grown obstacles and stays in the shrunk workspace."""
        seg = LineString([tuple(a), tuple(b)]) if np.any(a != b) else Point(tuple(a))
        return (self.blocked is None or not self.blocked.intersects(seg)) and (self.free is None or
                                                                               self.free.covers(seg))

    def paths(self, points: np.ndarray) -> tuple[np.ndarray, list[list[np.ndarray]]]:
        """(D, P) for the query ``points`` (k, 2): D[i, j] the shortest distance from point i to
        point j (inf when none), P[i][j] its polyline (m, 2) from point i to point j."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        k, n = len(points), len(self.corners)
        nodes = np.vstack([points, self.corners])
        dist = np.full((k + n, k + n), np.inf)
        dist[k:, k:] = self._corner_dist
        for i in range(k):
            dist[i, i] = 0.0
            for j in range(k + n):
                if j != i and (j < i or j >= k) and self.visible(nodes[i], nodes[j]):
                    dist[i, j] = dist[j, i] = float(np.linalg.norm(nodes[i] - nodes[j]))
        graph = np.where(np.isfinite(dist), dist, 0.0)
        np.fill_diagonal(graph, 0.0)
        D, pred = shortest_path(graph, method="D", directed=False, return_predecessors=True, indices=range(k))
        out: list[list[np.ndarray]] = []
        for i in range(k):
            row = []
            for j in range(k):
                if not np.isfinite(D[i, j]):
                    row.append(np.zeros((0, 2)))
                    continue
                chain, v = [j], j
                while v != i:
                    v = int(pred[i, v])
                    chain.append(v)
                row.append(nodes[chain[::-1]].copy())
            out.append(row)
        return D[:, :k], out


@dataclass(frozen=True)
class TaskRoute:
    """The route of a mission: ``order`` the task indices in visiting order, ``legs`` the
    polylines start -> first task -> ... -> last task (-> end point when there is one), and
    ``length`` their total length (m)."""

    order: tuple[int, ...]
    legs: tuple[np.ndarray, ...]
    length: float


def task_order(dist: np.ndarray, *, dwell: Sequence[float], speed: float,
               precedence: Sequence[tuple[int, int]] = (), deadlines: Mapping[int, float] | None = None,
               has_end: bool = True, time_limit: float = 1.0) -> list[int] | None:
    """The visiting order of K tasks minimising the travel distance (module docstring).

    ``dist`` (K+2, K+2): node 0 the start, 1..K the tasks, K+1 the end (ignored when not
    ``has_end``: the route then ends at its last task). ``dwell[i]`` seconds at task i,
    ``speed`` m/s of the travel times, ``precedence`` pairs (i, j): task i visited before task
    j, ``deadlines`` {i: latest start time of task i in s}. None when the solver finds no
    order within ``time_limit`` s (e.g. contradictory precedences or unreachable tasks).
    """
    K = len(dwell)
    if K == 0:
        return []
    D = np.array(dist, dtype=float)
    if not has_end:
        D[:, K + 1] = 0.0
    if not np.all(np.isfinite(D[np.ix_(range(K + 1), range(1, K + 2))][~np.eye(K + 1, dtype=bool)])):
        return None
    big = np.where(np.isfinite(D), np.round(D / UNIT), 0).astype(np.int64)
    manager = pywrapcp.RoutingIndexManager(K + 2, 1, [0], [K + 1])
    routing = pywrapcp.RoutingModel(manager)

    def travel(i: int, j: int) -> int:
        return int(big[manager.IndexToNode(i), manager.IndexToNode(j)])

    transit = routing.RegisterTransitCallback(travel)
    routing.SetArcCostEvaluatorOfAllVehicles(transit)
    service = [0.0] + [float(d) for d in dwell] + [0.0]
    v = max(float(speed), 1e-6)

    def duration(i: int, j: int) -> int:  # deciseconds: the dwell at i, then the travel i -> j
        a, b = manager.IndexToNode(i), manager.IndexToNode(j)
        return int(math.ceil(10 * (service[a] + big[a, b] * UNIT / v)))

    horizon = int(10 * (sum(service) + big.sum() * UNIT / v)) + 10
    routing.AddDimension(routing.RegisterTransitCallback(duration), horizon, horizon, True, "time")
    time_dim = routing.GetDimensionOrDie("time")
    solver = routing.solver()
    for i, j in precedence:
        solver.Add(time_dim.CumulVar(manager.NodeToIndex(i + 1)) <= time_dim.CumulVar(manager.NodeToIndex(j + 1)))
    for i, b in (deadlines or {}).items():
        time_dim.CumulVar(manager.NodeToIndex(i + 1)).SetMax(int(math.floor(10 * b)))
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    params.time_limit.FromMilliseconds(max(int(1000 * time_limit), 10))
    if K <= 8:  # small: the local search converges in a fraction of that
        params.solution_limit = 2000
    sol = routing.SolveWithParameters(params)
    if sol is None:
        return None
    order, idx = [], routing.Start(0)
    while not routing.IsEnd(idx):
        node = manager.IndexToNode(idx)
        if 1 <= node <= K:
            order.append(node - 1)
        idx = sol.Value(routing.NextVar(idx))
    return order


# ----------------------------------------------------------------------------- from a specification
def target_point(region: Region, inset: float = 0.0) -> np.ndarray:
    """A point deep inside ``region`` at t = 0: its centroid when that lies at least ``inset``
    inside, else the pole of inaccessibility (shapely's polylabel)."""
    poly = region.polygon
    c = poly.centroid
    if poly.contains(c) and poly.exterior.distance(c) >= inset:
        return np.array([c.x, c.y])
    p = polylabel(poly, tolerance=max(1e-3, 1e-3 * math.sqrt(poly.area)))
    return np.array([p.x, p.y])


def nearest_target(regions: Mapping[str, Region], names: Sequence[str], here: np.ndarray,
                   inset: float = 0.0) -> np.ndarray | None:
    """:func:`target_point` of the region among ``names`` nearest ``here`` at t = 0 (the first
    of equally near ones); None for no names."""
    if not names:
        return None
    p = Point(float(here[0]), float(here[1]))
    return target_point(min((regions[n] for n in names), key=lambda r: r.polygon.distance(p)), inset)


def avoided_regions(spec: Formula) -> set[str]:
    """Names of the regions the NNF ``spec`` avoids at all times: the atoms under a top-level
    ``G`` that occur there only negated (``G !(O1 | O2)``, ``G !O1 & G !O2``)."""
    nnf = to_nnf(spec)
    conjuncts = list(nnf.args) if isinstance(nnf, And) else [nnf]
    out: set[str] = set()
    for c in conjuncts:
        if not isinstance(c, Always) or c.interval.lo > 0 or math.isfinite(c.interval.hi):
            continue
        parts = list(c.arg.args) if isinstance(c.arg, And) else [c.arg]
        out |= {f.arg.name for f in parts if isinstance(f, Not) and isinstance(f.arg, Atom)}
    return out


def precedences(spec: Formula, tasks: Sequence[Formula]) -> list[tuple[int, int]]:
    """(i, j) pairs "task i before task j" from the top-level ``!B U A`` clauses of the NNF
    ``spec`` (A an atom of task i, B one of task j: B is not entered before A)."""
    nnf = to_nnf(spec)
    conjuncts = list(nnf.args) if isinstance(nnf, And) else [nnf]
    names = [atoms(t) for t in tasks]
    out = []
    for c in conjuncts:
        if isinstance(c, Until) and isinstance(c.left, Not) and isinstance(c.left.arg, Atom):
            later, first = c.left.arg.name, atoms(c.right)
            for i, ni in enumerate(names):
                for j, nj in enumerate(names):
                    if i != j and ni & first and later in nj:
                        out.append((i, j))
    return out


def route_of(regions: Mapping[str, Region], workspace: Region | None, spec: Formula, tasks: Sequence[Eventually],
             start: np.ndarray, end_point: np.ndarray | None, *, clearance: float, speed: float,
             inset: float = 0.0, dwell: Sequence[float] | None = None, time_limit: float = 1.0
             ) -> TaskRoute | None:
    """The route through the ``tasks`` of ``spec`` (each task's target: :func:`target_point`
    of its nearest region) from ``start`` to ``end_point`` (None: no end), around the static
    regions the spec avoids (:func:`avoided_regions`) grown by ``clearance``; None when a task
    cannot be reached or no order satisfies the precedences and deadlines."""
    avoid = [regions[n].polygon for n in sorted(avoided_regions(spec)) if n in regions and not regions[n].is_moving]
    graph = VisibilityGraph(avoid, workspace.polygon if workspace is not None else None, clearance)
    start = np.asarray(start, dtype=float)
    targets = [nearest_target(regions, [n for n in sorted(atoms(t)) if n in regions], start, inset) for t in tasks]
    if any(t is None for t in targets):
        return None
    pts = [start, *targets] + ([np.asarray(end_point, dtype=float)] if end_point is not None else [start])
    D, P = graph.paths(np.array(pts))
    deadlines = {i: t.interval.hi for i, t in enumerate(tasks) if math.isfinite(t.interval.hi)}
    order = task_order(D, dwell=dwell if dwell is not None else [0.0] * len(tasks), speed=speed,
                       precedence=precedences(spec, tasks), deadlines=deadlines, has_end=end_point is not None,
                       time_limit=time_limit)
    if order is None:
        return None
    nodes = [0] + [i + 1 for i in order] + ([len(tasks) + 1] if end_point is not None else [])
    legs = tuple(P[a][b] for a, b in zip(nodes, nodes[1:], strict=False))
    return TaskRoute(tuple(order), legs, float(sum(D[a, b] for a, b in zip(nodes, nodes[1:], strict=False))))
