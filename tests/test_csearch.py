"""The compiled grid search is ``GridSearch``: the same cells expanded, the same result, whole or
in parts, with and without extra costs (random grids as the oracle's inputs)."""
import numpy as np
import pytest

from kcpmpc.planning.csearch import CompiledGridSearch, grid_search_for
from kcpmpc.planning.native import search_compiler
from kcpmpc.planning.grid import GridSearch

needs_compiler = pytest.mark.skipif(search_compiler() is None, reason="no C compiler")


@needs_compiler
def test_the_compiled_search_expands_what_grid_search_expands_whole_and_in_parts():
    rng = np.random.default_rng(3)
    for trial in range(60):
        nx, ny = (int(n) for n in rng.integers(3, 40, 2))
        free = rng.random((nx, ny)) > rng.uniform(0.0, 0.45)
        start = tuple(int(v) for v in rng.integers(0, [nx, ny]))
        goal = tuple(int(v) for v in rng.integers(0, [nx, ny]))
        free[start] = True
        extra = rng.uniform(0, 10, (nx, ny)) * (rng.random((nx, ny)) < 0.3) if trial % 3 == 0 else None
        parts = [int(rng.integers(1, 30)) for _ in range(100)] if trial % 2 else [None]
        python, compiled = GridSearch(free, start, goal, extra), CompiledGridSearch(free, start, goal, extra)
        for expansions in parts:
            done = python.run(expansions)
            assert compiled.run(expansions) == done
            assert (compiled.expanded, compiled.complete, compiled.exhausted) == \
                (python.expanded, python.complete, python.exhausted)
            assert compiled.result() == python.result()
            if done:
                break


@needs_compiler
def test_a_deadline_in_the_past_stops_the_compiled_search_after_its_first_cells():
    free = np.ones((60, 60), dtype=bool)
    free[5:60, 30] = False   # a wall to go round: hundreds of cells
    search = grid_search_for(free, (0, 0), (59, 59))
    assert isinstance(search, CompiledGridSearch)
    assert not search.run(deadline=0.0)   # perf_counter's clock is far past 0
    partial = search.result()
    assert not partial.complete and search.expanded == 64   # the clock is read every 64 cells
    assert search.run()                  # goes on to the goal
    assert search.result().cells[-1] == (59, 59)


def test_without_the_library_the_python_search_runs(monkeypatch):
    from kcpmpc.planning import csearch
    monkeypatch.setattr(csearch, "compiled_search_library", lambda: None)
    assert isinstance(csearch.grid_search_for(np.ones((3, 3), dtype=bool), (0, 0), (2, 2)), GridSearch)


def _random_grid(rng):
    from kcpmpc.planning.grid import Grid
    nx, ny = (int(n) for n in rng.integers(4, 50, 2))
    res = float(rng.choice([0.05, 0.1, 0.037]))
    lower = rng.normal(size=2)
    free = rng.random((nx, ny)) > rng.uniform(0.0, 0.45)
    xs, ys = lower[0] + (np.arange(nx) + 0.5) * res, lower[1] + (np.arange(ny) + 0.5) * res
    centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    return lambda: Grid(lower, res, nx, ny, centres, free)


@needs_compiler
def test_the_compiled_segment_checks_answer_as_the_python_ones(monkeypatch):
    """``Grid.visible``, the path's shortcutting and ``Grid.region`` in C against the numpy
    samples, the Python shortcut loop and scipy's labelling (the same grid built twice, the
    second without the library)."""
    from scipy import ndimage
    from kcpmpc.planning import grid
    from kcpmpc.planning.replans import Replanning
    rng = np.random.default_rng(5)
    library = grid.compiled_search_library()
    for trial in range(50):
        make = _random_grid(rng)
        monkeypatch.setattr(grid, "compiled_search_library", lambda: library)
        compiled = make()
        monkeypatch.setattr(grid, "compiled_search_library", lambda: None)
        python = make()
        size = np.array([compiled.nx, compiled.ny]) * compiled.resolution
        a = compiled.lower + rng.uniform(-0.2, 1.2, 2) * size   # from outside the box too
        B = compiled.lower + rng.uniform(-0.2, 1.2, (int(rng.integers(1, 40)), 2)) * size
        assert np.array_equal(compiled.visible(a, B), python.visible(a, B))
        walk = rng.integers(-1, 2, (int(rng.integers(2, 150)), 2)) * compiled.resolution
        pts = np.vstack([a, compiled.centres[rng.integers(len(compiled.centres))] + np.cumsum(walk, axis=0)])
        assert np.array_equal(Replanning._shortcut(compiled, pts), Replanning._shortcut(python, pts))
        cell = tuple(int(v) for v in rng.integers(0, [compiled.nx, compiled.ny]))
        labels = ndimage.label(compiled.free)[0]
        assert np.array_equal(compiled.region(cell), labels == labels[cell])


@needs_compiler
@pytest.mark.parametrize("t", [0.0, 1.7])
def test_the_compiled_discs_field_is_the_numpy_one(monkeypatch, t):
    """The grid's field of circles (static and moving, at rest and at a time t) and a polygon,
    in C (``native``'s grid_discs) and without the library (each circle's ``static_distance``):
    the same numbers, bit for bit, and the same free cells."""
    from kcpmpc.planning import field
    from kcpmpc.planning.reference import ReferenceGenerator
    from kcpmpc.world.obstacles import Circle, Polygon
    rng = np.random.default_rng(11)
    library = field.compiled_search_library()
    for trial in range(20):
        obstacles = [Circle(rng.uniform(-2, 2, 2), float(rng.uniform(0.05, 0.6)),
                            velocity=rng.uniform(-0.3, 0.3, 2) if k % 2 else (0.0, 0.0),
                            reverse_every=2.5 if k % 3 == 0 else None) for k in range(int(rng.integers(1, 7)))]
        obstacles.append(Polygon([[1.0, -0.5], [1.6, -0.5], [1.6, 0.1], [1.0, 0.1]]))
        delta, radius = float(rng.uniform(0, 0.2)), float(rng.uniform(0, 0.3))
        grids = []
        for lib in (library, None):
            monkeypatch.setattr(field, "compiled_search_library", lambda lib=lib: lib)
            rg = ReferenceGenerator(workspace=([-3.0, -3.0], [3.0, 3.0]), resolution=0.07)
            grids.append(rg._build_grid(np.array([-2.5, -2.5]), np.array([2.5, 2.5]), obstacles, t, delta, radius))
        assert np.array_equal(grids[0].clearance, grids[1].clearance)
        assert np.array_equal(grids[0].free, grids[1].free)
        assert (~grids[0].free).any()
