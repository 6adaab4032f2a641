"""``LidarPlant``: any plant whose obstacles are what its lidar perceives.

The wrapper scans after every ``reset`` and ``apply`` (the inner plant's own ``scan()`` when it
is a ``ScanningPlant``: IR-SIM's ``lidar2d``, a physics engine's ray casts; otherwise a
simulated ``kcpmpc.world.Lidar`` cast against the inner plant's obstacles, the ground truth, and
the outline of ``occupancy``'s blocked cells when given: a mapped scenario),
runs ``Perception.update`` on the scan, and returns the tracked obstacles from ``obstacles()``.
The closed loop and the controllers are unchanged; ``collided()`` is the inner plant's (a
simulator judging on its ground truth). ``perception_ms`` and ``track_counts`` record each
scan's perception time and number of tracks."""
from __future__ import annotations

from typing import Any, List, Optional

import numpy as np

from ..core import LaserScan, Plant, ScanningPlant
from ..world import Lidar, Obstacle, OccupancyMap, System
from .scene import Perception

__all__ = ["LidarPlant"]


class LidarPlant:
    """``plant`` seen through a lidar (see the module): ``system`` gives the sensor's pose (the
    position and, when it has one, the heading; else heading 0); ``lidar`` the simulated sensor
    (needed unless ``plant`` has its own ``scan()``), which also sees ``occupancy``'s cells."""

    def __init__(self, plant: Plant, system: System, lidar: Optional[Lidar] = None,
                 perception: Optional[Perception] = None, occupancy: Optional[OccupancyMap] = None):
        if lidar is None and not isinstance(plant, ScanningPlant):
            raise ValueError("lidar: the plant has no scan() of its own, so a Lidar is needed")
        self.plant, self.system, self.lidar = plant, system, lidar
        self.occupancy = occupancy
        self.perception = perception or Perception()
        self.dt = plant.dt
        self.perception_ms: List[float] = []
        self.track_counts: List[int] = []
        self._x = np.zeros(system.n_x)
        self._seen: List[Obstacle] = []
        self._rng = np.random.default_rng(0)

    @property
    def t(self) -> float:
        return self.plant.t

    def scan(self) -> LaserScan:
        """The scan at the last state: the inner plant's own, else the simulated lidar's."""
        if self.lidar is None:
            return self.plant.scan()  # type: ignore[attr-defined]  # a ScanningPlant (checked)
        x = self._x
        heading = 0.0 if self.system.heading_index is None else float(x[self.system.heading_index])
        pose = np.array([*self.system.position(x), heading])
        segments = None if self.occupancy is None else self.occupancy.boundary
        return self.lidar.scan(self.plant.obstacles(), pose, self.t, self._rng, segments=segments)

    def _perceive(self) -> None:
        self._seen = self.perception.update(self.scan())
        self.perception_ms.append(self.perception.elapsed_ms)
        self.track_counts.append(self.perception.track_count)

    def reset(self, x0: Optional[np.ndarray] = None, seed: Any = None) -> np.ndarray:
        """Reset the inner plant and the tracks; the lidar's noise is drawn from a stream of its
        own (from ``seed``), so the inner plant's draws are those of a run without the lidar."""
        self._x = self.plant.reset(x0, seed)
        self._rng = (seed.spawn(1)[0] if isinstance(seed, np.random.Generator)
                     else np.random.default_rng([0 if seed is None else int(seed), 23]))
        self.perception.reset()
        self.perception_ms, self.track_counts = [], []
        self._perceive()
        return self._x

    def apply(self, u: np.ndarray) -> np.ndarray:
        self._x = self.plant.apply(u)
        self._perceive()
        return self._x

    def obstacles(self) -> List[Obstacle]:
        return list(self._seen)

    def collided(self) -> bool:
        return bool(self.plant.collided())

    def record(self) -> dict:
        """The result file's perception fields: ``obstacle_source`` "lidar", the simulated
        lidar's block (null for the plant's own), the tracks after every scan, the
        perception time per scan [ms] (median, p95) and the perception's own fields
        (``Perception.record``)."""
        ms = np.asarray(self.perception_ms if self.perception_ms else [0.0])
        return {"obstacle_source": "lidar", "lidar": None if self.lidar is None else self.lidar.to_dict(),
                "tracks_per_step": list(self.track_counts),
                "perception_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95))},
                **self.perception.record()}
