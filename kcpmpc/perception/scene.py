"""One call per scan from a ``LaserScan`` to the obstacles the controller takes: the scan's
convex obstacles (``convex.scan_obstacles``), its objects tracked across scans
(``tracking.Tracker``) and its walls as seen now (structure: static, not tracked)."""
from __future__ import annotations

import time
from typing import List, Optional

from ..core import LaserScan
from ..world import Obstacle, Slots
from .convex import Depths, Perceived, ShapeSettings, scan_obstacles
from .tracking import Track, Tracker, TrackerSettings

__all__ = ["Perception"]


class Perception:
    """``update(scan)`` -> the obstacles perceived now: the tracks' snapshots (``Tracker.obstacles``)
    then the scan's walls. ``last`` is the last scan's ``Perceived``, ``tracks`` the tracks,
    ``elapsed_ms`` the last update's wall time; ``depths`` the objects' depths behind their
    returns (``scan_obstacles``; None: ``shapes.depth``)."""

    def __init__(self, shapes: Optional[ShapeSettings] = None, tracking: Optional[TrackerSettings] = None):
        self.shapes = shapes or ShapeSettings()
        if not isinstance(self.shapes, ShapeSettings):
            raise ValueError(f"perception.shapes: must be a ShapeSettings, got {shapes!r}")
        self.tracker = Tracker(tracking or TrackerSettings())
        self.last: Optional[Perceived] = None
        self.elapsed_ms = 0.0
        self.depths: Optional[Depths] = None   # the objects' depths behind their returns (None: shapes.depth)

    @property
    def slots(self) -> Slots:
        """The MPC's slots for what this perceives (``ShapeSettings.slots``)."""
        return self.shapes.slots

    def reset(self) -> None:
        self.tracker.reset()
        self.last = None

    @property
    def tracks(self) -> List[Track]:
        return self.tracker.tracks

    @property
    def track_count(self) -> int:
        return self.tracker.count

    def record(self) -> dict:
        """The result file's fields of this perception beyond the plant's (none here)."""
        return {}

    def update(self, scan: LaserScan) -> List[Obstacle]:
        t0 = time.perf_counter()
        self.last = seen = scan_obstacles(scan, self.shapes, self.depths)
        self.tracker.update(scan, seen.objects)
        out = self.given(seen)
        self.elapsed_ms = 1e3 * (time.perf_counter() - t0)
        return out

    def given(self, seen: Perceived) -> List[Obstacle]:
        """The obstacles ``update`` gives for the scan perceived as ``seen`` (after the tracker's
        update): the tracks' snapshots, then the scan's walls."""
        return self.tracker.obstacles() + seen.walls
