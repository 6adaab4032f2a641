"""Tests for kcpmpc.world.obstacles: exact signed distances, motion, half-space lower bounds."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.path import Path as MplPath
from scipy.spatial import ConvexHull

from kcpmpc.world.obstacles import (Circle, ObstacleSet, Polygon, Workspace,
                              min_signed_distance, obstacle_from_dict)

SQUARE = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]  # counter-clockwise
TRIANGLE = [[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]]
S5 = math.sqrt(5.0)


# -- signed distances ---------------------------------------------------------------------------
@pytest.mark.parametrize("p, expected", [
    ([3.0, 0.0], 2.0), ([0.0, 0.0], -1.0), ([0.5, 0.0], -0.5), ([1.0, 0.0], 0.0), ([0.0, -4.0], 3.0),
])
def test_circle_signed_distance(p, expected):
    c = Circle([0.0, 0.0], 1.0)
    assert c.signed_distance(p) == pytest.approx(expected)
    assert c.signed_distance(p, radius=0.25) == pytest.approx(expected - 0.25)


@pytest.mark.parametrize("p, expected", [
    ([0.5, 0.5], -0.5),                 # centre: every edge at 0.5
    ([0.9, 0.5], -0.1),                 # inside, nearest edge x = 1
    ([0.5, 1.0], 0.0),                  # on an edge
    ([1.0, 1.0], 0.0),                  # on a vertex
    ([0.5, 1.5], 0.5),                  # outside, nearest feature an edge
    ([2.0, 2.0], math.sqrt(2.0)),       # outside, nearest feature the vertex (1, 1)
    ([-0.3, -0.4], 0.5),                # outside, nearest feature the vertex (0, 0)
    ([1.2, 0.5], 0.2),
])
def test_square_signed_distance(p, expected):
    for verts in (SQUARE, SQUARE[::-1]):  # either orientation
        sq = Polygon(verts)
        assert sq.signed_distance(p) == pytest.approx(expected, abs=1e-12)
        assert sq.signed_distance(p, radius=0.1) == pytest.approx(expected - 0.1, abs=1e-12)


@pytest.mark.parametrize("p, expected", [
    ([-1.0, -1.0], math.sqrt(2.0)),     # vertex (0, 0)
    ([3.0, 0.0], 1.0),                  # vertex (2, 0), beyond the hypotenuse's end
    ([0.0, 2.0], 1.0),                  # vertex (0, 1)
    ([1.0, -0.5], 0.5),                 # below the bottom edge
    ([2.0, 1.0], 2.0 / S5),             # the hypotenuse x + 2y = 2: (2 + 2 - 2)/sqrt 5
    ([0.1, 0.1], -0.1),                 # inside, nearest the legs
    ([1.0, 0.4], -0.2 / S5),            # inside, nearest the hypotenuse: (1 + 0.8 - 2)/sqrt 5
])
def test_triangle_signed_distance(p, expected):
    tri = Polygon(TRIANGLE)
    assert tri.signed_distance(p) == pytest.approx(expected, abs=1e-12)
    assert tri.signed_distance(p, radius=0.05) == pytest.approx(expected - 0.05, abs=1e-12)


def test_vectorised_points_and_times():
    tri = Polygon(TRIANGLE, velocity=[1.0, 0.0])
    pts = np.array([[-1.0, -1.0], [3.0, 0.0], [0.1, 0.1]])
    d = tri.signed_distance(pts)
    assert d.shape == (3,)
    np.testing.assert_allclose(d, [math.sqrt(2.0), 1.0, -0.1])
    # one time per point: the triangle has moved by t along x
    moved = tri.signed_distance(pts + [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], t=np.array([0.0, 1.0, 2.0]))
    np.testing.assert_allclose(moved, d)


def test_polygon_stored_counter_clockwise_and_centroid():
    tri = Polygon(TRIANGLE[::-1])
    assert tri.area > 0
    assert tri.to_dict()["vertices"] == TRIANGLE  # the clockwise input, reversed
    np.testing.assert_allclose(tri.center_at(0.0), [2.0 / 3.0, 1.0 / 3.0])


# -- motion ---------------------------------------------------------------------------------------
def test_constant_velocity():
    c = Circle([1.0, 2.0], 0.5, velocity=[0.2, -0.1])
    np.testing.assert_allclose(c.displacement(10.0), [2.0, -1.0])
    np.testing.assert_allclose(c.center_at(10.0), [3.0, 1.0])
    np.testing.assert_allclose(c.velocity_at(123.0), [0.2, -0.1])
    assert c.signed_distance([3.0, 1.0], t=10.0) == pytest.approx(-0.5)


@pytest.mark.parametrize("t, offset, sign", [
    (0.0, 0.0, 1.0), (2.0, 1.0, 1.0), (4.0, 2.0, -1.0), (6.0, 1.0, -1.0), (8.0, 0.0, 1.0),
    (10.0, 1.0, 1.0), (13.0, 1.5, -1.0),
])
def test_reverse_every_triangle_wave(t, offset, sign):
    T = 4.0  # samples at 0, T/2, T, 1.5T, 2T, 2.5T, 3.25T
    c = Circle([0.0, 0.0], 0.3, velocity=[0.5, 0.0], reverse_every=T)
    np.testing.assert_allclose(c.displacement(t), [offset, 0.0], atol=1e-12)
    np.testing.assert_allclose(c.velocity_at(t), [sign * 0.5, 0.0])


def test_displacement_vectorised_over_time():
    poly = Polygon(SQUARE, velocity=[0.0, 1.0], reverse_every=1.0)
    ts = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(poly.displacement(ts)[:, 1], [0.0, 0.5, 1.0, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(poly.velocity_at(ts)[:, 1], [1.0, 1.0, -1.0, -1.0, 1.0])
    np.testing.assert_allclose(poly.center_at(ts)[:, 1], [0.5, 1.0, 1.5, 1.0, 0.5], atol=1e-12)


def test_at_gives_a_static_copy():
    poly = Polygon(SQUARE, velocity=[1.0, 0.0], reverse_every=2.0)
    frozen = poly.at(3.0)  # displacement 1
    np.testing.assert_allclose(frozen.velocity, [0.0, 0.0])
    assert frozen.reverse_every is None
    for t in (0.0, 5.0):
        assert frozen.signed_distance([1.5, 0.5], t=t) == pytest.approx(-0.5)
    np.testing.assert_allclose(Circle([0, 0], 1.0, velocity=[0, 1]).at(2.0).center, [0.0, 2.0])


# -- half-spaces ----------------------------------------------------------------------------------
def test_circle_halfspace_values():
    c = Circle([1.0, 1.0], 0.5)
    a, off = c.halfspace([4.0, 5.0], radius=0.1)
    np.testing.assert_allclose(a, [0.6, 0.8])
    assert off == pytest.approx(-(0.6 + 0.8) - 0.5 - 0.1)
    a, off = c.halfspace([1.0, 1.0])  # at the centre: a fixed direction, still a lower bound
    np.testing.assert_allclose(a, [1.0, 0.0])
    assert a @ [1.0, 1.0] + off == pytest.approx(-0.5)


def test_polygon_halfspace_inside_uses_closest_edge():
    sq = Polygon(SQUARE)
    a, off = sq.halfspace([0.9, 0.4])
    np.testing.assert_allclose(a, [1.0, 0.0], atol=1e-12)
    assert off == pytest.approx(-1.0)
    a, off = sq.halfspace([2.0, 2.0])  # nearest point the vertex (1, 1)
    np.testing.assert_allclose(a, [1.0 / math.sqrt(2.0)] * 2)


def test_halfspace_with_motion():
    c = Circle([0.0, 0.0], 0.5, velocity=[1.0, 0.0], reverse_every=2.0)
    a, off = c.halfspace([3.0, 0.0], t=3.0)  # centre at x = 1
    np.testing.assert_allclose(a, [1.0, 0.0])
    assert a @ [3.0, 0.0] + off == pytest.approx(c.signed_distance([3.0, 0.0], t=3.0))


coord = st.floats(-3.0, 3.0, allow_nan=False)
point = st.tuples(coord, coord)


@st.composite
def obstacles(draw):
    velocity = draw(point)
    reverse = draw(st.one_of(st.none(), st.floats(0.1, 5.0)))
    if draw(st.booleans()):
        return Circle(draw(point), draw(st.floats(0.05, 2.0)), velocity, reverse)
    pts = np.array(draw(st.lists(point, min_size=3, max_size=9)))
    try:
        hull = ConvexHull(pts)
    except Exception:  # degenerate (collinear) draws
        hull = None
    if hull is None or hull.volume < 1e-3:
        pts = np.array(draw(point)) + np.array([[0.0, 0.0], [0.7, 0.1], [0.2, 0.6]])
        return Polygon(pts, velocity, reverse)
    return Polygon(pts[hull.vertices], velocity, reverse)


@settings(max_examples=150, deadline=None)
@given(obstacles(), point, st.lists(point, min_size=1, max_size=20), st.floats(0.0, 10.0),
       st.floats(0.0, 0.5))
def test_halfspace_is_a_lower_bound_and_tight(ob, p_ref, ps, t, radius):
    a, c = ob.halfspace(p_ref, t=t, radius=radius)
    assert np.linalg.norm(a) == pytest.approx(1.0)
    ps = np.array(ps + [p_ref])
    assert np.all(ps @ a + c <= ob.signed_distance(ps, t=t, radius=radius) + 1e-9)
    sd_ref = ob.signed_distance(p_ref, t=t, radius=radius)
    if sd_ref + radius > 1e-9 or isinstance(ob, Polygon):  # tight outside; polygons also inside
        assert a @ p_ref + c == pytest.approx(sd_ref, abs=1e-9)


@settings(max_examples=50, deadline=None)
@given(obstacles(), point, point)
def test_signed_distance_is_one_lipschitz(ob, p, q):
    gap = abs(ob.signed_distance(p) - ob.signed_distance(q))
    assert gap <= ob.lipschitz * math.dist(p, q) + 1e-9


def test_signed_distance_matches_dense_boundary_sampling():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(12, 2))
    poly = Polygon(pts[ConvexHull(pts).vertices])
    v = np.vstack([poly.vertices, poly.vertices[:1]])
    s = np.linspace(0.0, 1.0, 2001)[:, None, None]
    boundary = (v[:-1] + s * (v[1:] - v[:-1])).reshape(-1, 2)
    probe = rng.uniform(-3.0, 3.0, size=(200, 2))
    dist = np.min(np.linalg.norm(probe[:, None] - boundary[None], axis=2), axis=1)
    sd = poly.signed_distance(probe)
    np.testing.assert_allclose(np.abs(sd), dist, atol=2e-3)
    inside = MplPath(poly.vertices).contains_points(probe)   # an independent point-in-polygon test
    assert np.array_equal(sd < 0, inside)


# -- many obstacles -------------------------------------------------------------------------------
def _mixed():
    return [Circle([1.0, 0.0], 0.3, [0.0, 0.1], 4.0), Circle([0.0, 1.0], 0.2),
            Polygon(SQUARE, velocity=[0.05, 0.0]), Polygon(TRIANGLE, [0.1, 0.2], 3.0),
            Polygon([[2, 2], [3, 2], [3.2, 2.5], [2.8, 3], [2, 2.8]])]


def test_min_signed_distance():
    obs = _mixed()
    rng = np.random.default_rng(1)
    pts = rng.uniform(-2, 4, size=(40, 2))
    for t in (0.0, 2.5, 7.0):
        expected = np.min([ob.signed_distance(pts, t, 0.1) for ob in obs], axis=0)
        np.testing.assert_allclose(min_signed_distance(obs, pts, t, radius=0.1), expected)
        np.testing.assert_allclose(ObstacleSet(obs).min_signed_distance(pts, t, 0.1), expected)
        assert min_signed_distance(obs, pts[0], t) == pytest.approx(
            min(ob.signed_distance(pts[0], t) for ob in obs))
    assert min_signed_distance([], [0.0, 0.0], 0.0) == math.inf
    assert np.all(min_signed_distance([], pts, 0.0) == math.inf)


# -- workspace ------------------------------------------------------------------------------------
def test_workspace():
    ws = Workspace([-1.0, -2.0], [1.0, 2.0])
    pts = np.array([[0.0, 0.0], [0.5, 1.9], [2.0, 0.0], [2.0, 3.0], [1.0, 0.0]])
    np.testing.assert_allclose(ws.signed_distance(pts), [1.0, 0.1, -1.0, -math.sqrt(2.0), 0.0])
    assert ws.signed_distance([0.0, 0.0], radius=0.3) == pytest.approx(0.7)
    A, c = ws.halfspaces(radius=0.1)
    assert A.shape == (4, 2) and c.shape == (4,)
    rng = np.random.default_rng(3)
    probe = rng.uniform(-3, 3, size=(500, 2))
    in_box = np.all((probe >= [-0.9, -1.9]) & (probe <= [0.9, 1.9]), axis=1)
    assert np.array_equal(np.all(probe @ A.T + c >= 0, axis=1), in_box)
    assert np.array_equal(ws.signed_distance(probe, radius=0.1) >= 0, in_box)
    assert ws.to_dict() == {"lower": [-1.0, -2.0], "upper": [1.0, 2.0]}


# -- construction and bad input -------------------------------------------------------------------
def test_to_dict_round_trip():
    for ob in _mixed():
        assert obstacle_from_dict(ob.to_dict()) == ob
    d = Circle([0, 0], 1.0).to_dict()
    assert d == {"shape": "circle", "center": [0.0, 0.0], "radius": 1.0}
    d = Polygon(SQUARE, [1, 0], 2.0).to_dict()
    assert d["reverse_every"] == 2.0 and d["vertices"] == SQUARE


@pytest.mark.parametrize("make, field", [
    (lambda: Polygon([[0, 0], [2, 0], [1, 0.2], [1, 2]]), "not convex"),   # reflex corner
    (lambda: Polygon([[0, 0], [2, 0], [0.5, 1], [1, -1], [1.5, 1]]), "not convex"),  # star
    (lambda: Polygon([[0, 0], [1, 0], [2, 0]]), "zero area"),
    (lambda: Polygon([[0, 0], [1, 0]]), "vertices: needs at least 3"),
    (lambda: Polygon([[0, 0], [1, 0], [1, 0], [0, 1]]), "coincide"),
    (lambda: Circle([0, 0], 0.0), "radius: must be > 0"),
    (lambda: Circle([0, 0], -1.0), "radius: must be > 0"),
    (lambda: Circle([0, 0], True), "radius: must be a number"),
    (lambda: Circle([0, 0, 0], 1.0), "center: needs 2 numbers"),
    (lambda: Circle([0, float("nan")], 1.0), "center[1]: must be finite"),
    (lambda: Circle([0, 0], 1.0, reverse_every=0.0), "reverse_every: must be > 0"),
    (lambda: Circle([0, 0], 1.0, velocity=[1.0]), "velocity: needs 2 numbers"),
    (lambda: Workspace([0, 0], [1, 0]), "lower: must be < upper"),
    (lambda: obstacle_from_dict({"shape": "square"}), "shape: must be"),
    (lambda: obstacle_from_dict({"shape": "circle", "center": [0, 0]}), "radius: required"),
    (lambda: obstacle_from_dict({"shape": "circle", "center": [0, 0], "radius": 1, "vel": [0, 0]}),
     "unknown key 'vel'"),
    (lambda: obstacle_from_dict({"shape": "polygon", "vertices": SQUARE, "radius": 1}),
     "unknown key 'radius'"),
    (lambda: obstacle_from_dict([1, 2]), "must be an object"),
])
def test_bad_input_raises_value_error(make, field):
    with pytest.raises(ValueError) as info:
        make()
    assert field in str(info.value)


def test_collinear_vertices_are_accepted():
    poly = Polygon([[0, 0], [0.5, 0], [1, 0], [1, 1], [0, 1]])
    assert poly.signed_distance([0.5, -0.5]) == pytest.approx(0.5)
