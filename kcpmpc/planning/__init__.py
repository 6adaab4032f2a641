"""Reference generators (Algorithm 1, line 9) and their occupancy grid.

Modules: grid, reference, car_reference, csearch, extents, field, native, replans, route, waypoint.
"""
from .grid import (Blockers, Grid, GridSearch, Search, arc_lengths, astar, grid_search, path_segments, point_at,
                   project, project_segments)
from .reference import (ReferenceGenerator, TargetOnlyReference)
from .car_reference import (CarReference, car_reference_options)
from .csearch import (CompiledGridSearch, grid_search_for)
from .extents import (Extents, MAX_SWEEP_SAMPLES, SCREEN_SLACK, as_point, has_extent, is_static, same_values,
                      swept_distance, workspace_bounds)
from .field import (AUTO_PAD, AUTO_PAD_LARGE, MAX_CELLS, ObstacleField)
from .native import (SearchLibrary, compiled_search_library, search_compiler)
from .replans import (PlanJob, Replanning, SEARCH_FIRST_CELLS, SHORTCUT_CELLS, SHORTCUT_CHUNK)
from .route import (PathChecks, interpolate)
from .waypoint import (LOOKAHEAD_FRACTIONS, Waypoints)

__all__ = ['Blockers', 'Grid', 'GridSearch', 'Search', 'arc_lengths', 'astar', 'grid_search',
           'path_segments', 'point_at', 'project', 'project_segments', 'ReferenceGenerator',
           'TargetOnlyReference', 'CarReference', 'car_reference_options', 'CompiledGridSearch',
           'grid_search_for', 'Extents', 'MAX_SWEEP_SAMPLES', 'SCREEN_SLACK', 'as_point', 'has_extent',
           'is_static', 'same_values', 'swept_distance', 'workspace_bounds', 'AUTO_PAD', 'AUTO_PAD_LARGE', 'MAX_CELLS',
           'ObstacleField', 'SearchLibrary', 'compiled_search_library', 'search_compiler', 'PlanJob',
           'Replanning', 'SEARCH_FIRST_CELLS', 'SHORTCUT_CELLS', 'SHORTCUT_CHUNK', 'PathChecks', 'interpolate',
           'LOOKAHEAD_FRACTIONS', 'Waypoints']
