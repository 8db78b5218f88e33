"""Tests of encoders/regions.py: halfspace pieces, convex decomposition, sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely import affinity
from shapely.geometry import Polygon

from encoders.regions import (
    BOUNDARY_TOL,
    ConvexPiece,
    Region,
    RegionError,
    convex_decomposition,
    labels,
    margins,
)

SQUARE = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]
L_SHAPE = [[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 1.0], [1.0, 2.0], [0.0, 2.0]]
COMB = [[0, 0], [5, 0], [5, 3], [4, 3], [4, 1], [3, 1], [3, 3], [2, 3], [2, 1], [1, 1], [1, 3], [0, 3]]


def star(points: int, inner: float = 0.4) -> list[list[float]]:
    angles = np.linspace(0.0, 2 * math.pi, 2 * points, endpoint=False)
    return [[math.cos(a) * (1.0 if i % 2 == 0 else inner), math.sin(a) * (1.0 if i % 2 == 0 else inner)]
            for i, a in enumerate(angles)]


def assert_exact_cover(region: Region) -> None:
    """The pieces are convex, have disjoint interiors and their union is the polygon."""
    polys = [p.polygon() for p in region.pieces]
    for p in polys:
        assert p.is_valid
        assert p.convex_hull.area == pytest.approx(p.area, rel=1e-12)
    assert sum(p.area for p in polys) == pytest.approx(region.polygon.area, rel=1e-12)
    union = shapely.union_all(polys)
    assert union.symmetric_difference(region.polygon).area == pytest.approx(0.0, abs=1e-12)
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            assert polys[i].intersection(polys[j]).area == pytest.approx(0.0, abs=1e-12)


# ----------------------------------------------------------------------------- ConvexPiece


def test_piece_of_square_has_unit_outward_normals():
    piece = ConvexPiece.from_vertices(SQUARE)
    assert piece.H.shape == (4, 2) and piece.k.shape == (4,)
    np.testing.assert_allclose(np.linalg.norm(piece.H, axis=1), 1.0)
    # CCW edges from (0,0): bottom (0,-1), right (1,0), top (0,1), left (-1,0)
    np.testing.assert_allclose(piece.H, [[0, -1], [1, 0], [0, 1], [-1, 0]], atol=1e-15)
    np.testing.assert_allclose(piece.k, [0, 2, 2, 0], atol=1e-15)
    np.testing.assert_allclose(piece.vertices, SQUARE, atol=1e-12)


def test_piece_removes_collinear_and_repeated_vertices_and_accepts_clockwise():
    noisy = [[0, 0], [1, 0], [2, 0], [2, 0], [2, 2], [1, 2], [0, 2], [0, 1], [0, 0]]
    piece = ConvexPiece.from_vertices(noisy[::-1])  # clockwise, closed, collinear mid-points
    assert piece == ConvexPiece.from_vertices(SQUARE)
    assert hash(piece) == hash(ConvexPiece.from_vertices(SQUARE))


def test_piece_arrays_are_read_only_and_contains_uses_tolerance():
    piece = ConvexPiece.from_vertices(SQUARE)
    with pytest.raises(ValueError):
        piece.H[0, 0] = 5.0
    pts = np.array([[1, 1], [2, 1], [2 + 0.5 * BOUNDARY_TOL, 1], [2 + 1e-5, 1]])
    assert piece.contains(pts).tolist() == [True, True, True, False]
    moved = piece.translated([1.0, -1.0])
    np.testing.assert_allclose(moved.vertices, np.asarray(SQUARE) + [1.0, -1.0], atol=1e-12)


# ----------------------------------------------------------------------------- decomposition


def test_convex_polygon_is_one_piece():
    r = Region.from_coords("S", SQUARE)
    assert r.is_convex and len(r.pieces) == 1
    assert_exact_cover(r)


def test_l_shape_is_two_pieces_covering_it_exactly():
    r = Region.from_coords("L", L_SHAPE)
    assert not r.is_convex
    assert len(r.pieces) == 2  # the optimum: one diagonal from the reflex vertex
    assert_exact_cover(r)


@pytest.mark.parametrize("coords, most", [(COMB, 4), (star(5), 4), (star(8, 0.6), 9)])
def test_nonconvex_polygons_are_covered_exactly_by_few_pieces(coords, most):
    r = Region.from_coords("N", coords)
    assert_exact_cover(r)
    assert len(r.pieces) <= most


def test_decomposition_pieces_agree_with_polygon_membership():
    r = Region.from_coords("C", COMB)
    rng = np.random.default_rng(1)
    pts = rng.uniform([-0.5, -0.5], [5.5, 3.5], size=(2000, 2))
    in_pieces = np.any([p.contains(pts, tol=0.0) for p in r.pieces], axis=0)
    assert np.array_equal(in_pieces, r.contains(pts, 0.0))


def test_decomposition_handles_holes():
    outer = Polygon([[0, 0], [4, 0], [4, 4], [0, 4]], holes=[[[1, 1], [3, 1], [3, 3], [1, 3]]])
    pieces = convex_decomposition(outer)
    union = shapely.union_all([p.polygon() for p in pieces])
    assert union.symmetric_difference(outer).area == pytest.approx(0.0, abs=1e-12)


# ----------------------------------------------------------------------------- contains / distance


def test_contains_inside_boundary_outside():
    r = Region.from_coords("S", SQUARE)
    pts = np.array([[1, 1], [2, 1], [2, 2], [0, 0.3], [2 + 0.5 * BOUNDARY_TOL, 1], [2 + 1e-5, 1], [3, 3]])
    assert r.contains(pts, 0.0).tolist() == [True, True, True, True, True, False, False]


def test_contains_l_shape_notch_is_outside_but_its_edges_are_inside():
    r = Region.from_coords("L", L_SHAPE)
    pts = np.array([[1.5, 1.5], [1.0, 1.5], [1.5, 1.0], [1.0, 1.0], [0.5, 1.5], [1.5, 0.5]])
    assert r.contains(pts, 0.0).tolist() == [False, True, True, True, True, True]


def test_signed_distance_square():
    r = Region.from_coords("S", SQUARE)
    pts = np.array([[1, 1], [1.5, 1], [2, 1], [3, 1], [3, 3], [2 + 0.5 * BOUNDARY_TOL, 1]])
    np.testing.assert_allclose(r.signed_distance(pts, 0.0), [1.0, 0.5, 0.0, -1.0, -math.sqrt(2), 0.0], atol=1e-12)


def test_signed_distance_l_shape_uses_the_whole_boundary():
    r = Region.from_coords("L", L_SHAPE)
    # (1.5, 1.5) and (1.8, 1.8) are in the notch, 0.5 and 0.8 from its two edges; (1.5, 2.5) is
    # nearest to the corner (1, 2); (0.5, 1.8) is nearest to the top edge of the upper arm
    d = r.signed_distance(np.array([[1.5, 1.5], [1.8, 1.8], [1.5, 2.5], [0.5, 0.5], [0.5, 1.8]]), 0.0)
    np.testing.assert_allclose(d, [-0.5, -0.8, -math.sqrt(0.5), 0.5, 0.2], atol=1e-12)


def test_sign_of_distance_agrees_with_contains():
    r = Region.from_coords("N", star(5))
    rng = np.random.default_rng(7)
    pts = rng.uniform(-1.2, 1.2, size=(3000, 2))
    assert np.array_equal(r.signed_distance(pts, 0.0) >= 0, r.contains(pts, 0.0))


# ----------------------------------------------------------------------------- moving regions


def test_moving_region_translates():
    r = Region.from_coords("M", SQUARE, velocity=[-0.5, 0.25])
    assert r.is_moving
    t = 4.0
    expected = affinity.translate(r.polygon, -2.0, 1.0)
    assert r.polygon_at(t).equals(expected)
    (piece,) = r.pieces_at(t)
    np.testing.assert_allclose(piece.H, r.pieces[0].H)
    np.testing.assert_allclose(piece.k, r.pieces[0].k + r.pieces[0].H @ np.array([-2.0, 1.0]))
    assert Polygon(piece.vertices).equals(expected)
    # the same point is inside at t = 0 and outside at t = 4, and vice versa
    p = np.array([[1.8, 0.2], [-1.0, 2.0]])
    assert r.contains(p, [0.0, 0.0]).tolist() == [True, False]
    assert r.contains(p, [t, t]).tolist() == [False, True]
    # at t = 4 the square spans x in [-2, 0], y in [1, 3]
    np.testing.assert_allclose(r.signed_distance(p, [t, t]), [-math.hypot(1.8, 0.8), 1.0], atol=1e-12)
    np.testing.assert_allclose(r.signed_distance(p, 0.0), [0.2, -1.0], atol=1e-12)


def test_static_region_pieces_at_any_time_are_the_pieces():
    r = Region.from_coords("S", SQUARE)
    assert not r.is_moving
    assert r.pieces_at(10.0) == r.pieces
    assert r.polygon_at(10.0).equals(r.polygon)
    np.testing.assert_array_equal(r.velocity, [0.0, 0.0])


def test_labels_and_margins_use_sample_times():
    regions = {"S": Region.from_coords("S", SQUARE), "M": Region.from_coords("M", SQUARE, velocity=[1.0, 0.0])}
    positions = np.array([[1.0, 1.0], [3.0, 1.0], [3.5, 1.0]])  # samples at t = 0, 0.5, 1.0
    lab = labels(regions, positions, dt=0.5)
    mar = margins(regions, positions, dt=0.5)
    assert set(lab) == set(mar) == {"S", "M"}
    assert lab["S"].dtype == bool and lab["S"].tolist() == [True, False, False]
    # M spans x in [0.5 t, 2 + 0.5 * 2 t]: at t=0.5 s [0.5, 2.5], at 1.0 s [1, 3]
    assert lab["M"].tolist() == [True, False, False]
    np.testing.assert_allclose(mar["S"], [1.0, -1.0, -1.5])
    np.testing.assert_allclose(mar["M"], [1.0, -0.5, -0.5])
    positions2 = np.array([[1.0, 1.0], [2.25, 1.0], [2.9, 1.0]])
    assert labels(regions, positions2, dt=0.5)["M"].tolist() == [True, True, True]


# ----------------------------------------------------------------------------- validation


def test_clockwise_vertices_are_reoriented():
    cw = Region.from_coords("cw", SQUARE[::-1])
    ccw = Region.from_coords("ccw", SQUARE)
    assert cw.polygon.exterior.is_ccw
    assert cw.pieces == ccw.pieces
    cw_l = Region.from_coords("L", L_SHAPE[::-1])
    assert cw_l.polygon.equals(Region.from_coords("L", L_SHAPE).polygon)
    assert_exact_cover(cw_l)


def test_closing_vertex_is_accepted():
    r = Region.from_coords("S", SQUARE + [SQUARE[0]])
    assert r.polygon.area == pytest.approx(4.0)


@pytest.mark.parametrize(
    "coords, velocity, field, words",
    [
        ([[0, 0], [1, 1], [1, 0], [0, 1]], None, "polygon", "self-intersecting at (0.5, 0.5)"),
        ([[0, 0], [2, 0], [2, 2], [1, 0], [0, 2]], None, "polygon", "self-intersecting"),
        ([[0, 0], [1, 0]], None, "polygon", "at least 3 distinct vertices"),
        ([[0, 0], [1, 0], [0, 0], [1, 0]], None, "polygon", "at least 3 distinct vertices"),
        ([[0, 0], [1, 1], [2, 2]], None, "polygon", "zero area"),
        ([[0, 0], [1, 0], [float("nan"), 1]], None, "polygon", "finite"),
        ([[0, 0], [1, 0], [1, float("inf")]], None, "polygon", "finite"),
        ([[0, 0], [1, 0], ["a", 1]], None, "polygon", "pair of numbers"),
        ([[0, 0], [1, 0], [1, 1, 1]], None, "polygon", "pair of numbers"),
        ([[0, 0], [1, 0], [True, 1]], None, "polygon", "pair of numbers"),
        ("square", None, "polygon", "list of [x, y] vertices"),
        (SQUARE, [1.0], "velocity", "velocity"),
        (SQUARE, [1.0, float("nan")], "velocity", "finite"),
        (SQUARE, "fast", "velocity", "velocity"),
    ],
)
def test_invalid_regions_raise_region_error(coords, velocity, field, words):
    with pytest.raises(RegionError) as info:
        Region.from_coords("X", coords, velocity)
    assert isinstance(info.value, ValueError)
    assert info.value.field == field
    assert words in str(info.value)


def test_region_survives_pickling():
    import pickle

    r = Region.from_coords("L", L_SHAPE, velocity=[0.5, 0.0])
    r2 = pickle.loads(pickle.dumps(r))
    assert r2.pieces == r.pieces and r2.name == "L"
    pts = np.array([[0.5, 0.5], [2.4, 0.5]])  # body frame at t = 1: (0, 0.5) and (1.9, 0.5)
    assert r2.contains(pts, 1.0).tolist() == r.contains(pts, 1.0).tolist() == [True, True]
