"""Perception: what the robot's sensors report (range scans) turned into obstacles of ``kcpmpc.world``'s kinds and tracks across scans, every control step.

Modules: convex, mapping, plant, scene, segmentation, tracking.
"""
from .convex import (Perceived, ShapeSettings, scan_obstacles)
from .mapping import (MAX_SCAN_MAP_CELLS, MappingPerception, ScanMap)
from .plant import (LidarPlant)
from .scene import (Perception)
from .segmentation import (Breakpoints, Segments, segment)
from .tracking import (Track, Tracker, TrackerSettings, cv_predict, cv_update)

__all__ = ['Perceived', 'ShapeSettings', 'scan_obstacles', 'MAX_SCAN_MAP_CELLS', 'MappingPerception',
           'ScanMap', 'LidarPlant', 'Perception', 'Breakpoints', 'Segments', 'segment', 'Track', 'Tracker',
           'TrackerSettings', 'cv_predict', 'cv_update']
