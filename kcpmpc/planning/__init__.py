"""Reference generators (Algorithm 1, line 9) and their occupancy grid.

Modules: grid, reference, car_reference.
"""
from .grid import (Blockers, Grid, GridSearch, Search, arc_lengths, astar, grid_search, path_segments, point_at,
                   project, project_segments)
from .reference import (LOOKAHEAD_FRACTIONS, ReferenceGenerator, TargetOnlyReference, as_point)
from .car_reference import (CarReference, car_reference_options)

__all__ = ['Blockers', 'Grid', 'GridSearch', 'Search', 'arc_lengths', 'astar', 'grid_search',
           'path_segments', 'point_at', 'project', 'project_segments', 'LOOKAHEAD_FRACTIONS',
           'ReferenceGenerator', 'TargetOnlyReference', 'as_point', 'CarReference', 'car_reference_options']
