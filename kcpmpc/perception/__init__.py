"""Perception: what the robot's sensors report (range scans) turned into obstacles of
``kcpmpc.world``'s kinds and tracks across scans, every control step."""
from .segmentation import Breakpoints, Segments, segment
from .convex import Perceived, ShapeSettings, scan_obstacles
from .tracking import Track, Tracker, TrackerSettings, cv_predict, cv_update
from .scene import Perception
from .plant import LidarPlant

__all__ = ["Breakpoints", "Segments", "segment", "Perceived", "ShapeSettings", "scan_obstacles",
           "Track", "Tracker", "TrackerSettings", "cv_predict", "cv_update", "Perception", "LidarPlant"]
