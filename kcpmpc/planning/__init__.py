"""Reference generators (Algorithm 1, line 9) and their occupancy grid.

Modules: grid, csearch, extents, field, route, replans, waypoint, reference, car_reference.
"""
from .grid import (Blockers, Grid, GridSearch, Search, arc_lengths, astar, grid_search, path_segments, point_at,
                   project, project_segments)
from .csearch import (CompiledGridSearch, compiled_search_library, grid_search_for, search_compiler)
from .extents import (MAX_SWEEP_SAMPLES, SCREEN_SLACK, Extents, as_point, has_extent, is_static, swept_distance,
                      workspace_bounds)
from .field import (AUTO_PAD, AUTO_PAD_LARGE, MAX_CELLS, ObstacleField)
from .route import (PathChecks, interpolate)
from .replans import (SHORTCUT_CELLS, SHORTCUT_CHUNK, PlanJob, Replanning)
from .waypoint import (LOOKAHEAD_FRACTIONS, Waypoints)
from .reference import (ReferenceGenerator, TargetOnlyReference)
from .car_reference import (CarReference, car_reference_options)

__all__ = ['Blockers', 'Grid', 'GridSearch', 'Search', 'arc_lengths', 'astar', 'grid_search',
           'path_segments', 'point_at', 'project', 'project_segments', 'CompiledGridSearch',
           'compiled_search_library', 'grid_search_for', 'search_compiler', 'MAX_SWEEP_SAMPLES', 'SCREEN_SLACK',
           'Extents', 'as_point', 'has_extent', 'is_static', 'swept_distance', 'workspace_bounds', 'AUTO_PAD',
           'AUTO_PAD_LARGE', 'MAX_CELLS', 'ObstacleField', 'PathChecks', 'interpolate', 'SHORTCUT_CELLS',
           'SHORTCUT_CHUNK', 'PlanJob', 'Replanning', 'LOOKAHEAD_FRACTIONS', 'Waypoints', 'ReferenceGenerator',
           'TargetOnlyReference', 'CarReference', 'car_reference_options']
