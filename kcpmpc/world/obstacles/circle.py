"""The circle kind: a disc with ``center`` [x, y] (at t = 0) and ``radius`` > 0."""
from __future__ import annotations

from typing import Any, List, Optional, Sequence, Tuple

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ...core import check_number, check_vector
from .base import EPS, INERT_AT, STILL, Obstacle, read_keys

__all__ = ["Circle"]


class Circle(Obstacle):
    """A disc with ``center`` [x, y] (at t = 0) and ``radius`` > 0. Its slot parameters are the
    radius, its translation the centre (``anchor``)."""

    shape = "circle"
    exact_bounding_circle = True

    def __init__(self, center: ArrayLike, radius: float,
                 velocity: ArrayLike = STILL, reverse_every: Optional[float] = None):
        self.center = check_vector("center", center, 2)
        self.radius = check_number("radius", radius, greater_than=0)
        super().__init__(velocity, reverse_every)

    @property
    def reference_point(self) -> np.ndarray:
        return self.center

    @property
    def anchor(self) -> np.ndarray:
        return self.center

    @classmethod
    def param_count(cls, size: int) -> int:
        return 1

    def pack(self, size: int) -> np.ndarray:
        return np.array([self.radius])

    @classmethod
    def stack(cls, members: Sequence[Any], size: int) -> np.ndarray:
        return np.array([o.radius for o in members], dtype=float).reshape(-1, 1)

    @classmethod
    def inert(cls, size: int) -> Tuple[np.ndarray, np.ndarray]:
        return np.zeros(1), np.full(2, INERT_AT)   # a point circle far away

    @classmethod
    def stacked_distance(cls, p: np.ndarray, params: np.ndarray, size: int) -> np.ndarray:
        return np.hypot(p[..., 0], p[..., 1]) - params[:, 0]

    @classmethod
    def casadi_distance(cls, p: Any, params: Any, size: int) -> Any:
        """The exact distance, the square root smoothed by 1e-16 m^2 (at most 1e-8 m) so that it
        is differentiable at the centre."""
        return ca.sqrt(ca.sumsqr(p) + 1e-16) - params[0]

    def static_halfspaces(self, p: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """a = (p - centre)/||.||, c = -a'centre - r; (1, 0) at the centre."""
        diff = p - self.center
        norm = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)
        small = norm < EPS
        a = np.where(small[..., None], np.array([1.0, 0.0]), diff / np.where(small, 1.0, norm)[..., None])
        c = -(a[..., 0] * self.center[0] + a[..., 1] * self.center[1]) - self.radius
        return a[:, None, :], c[:, None]

    def bounding_circle(self) -> Tuple[np.ndarray, float]:
        return self.center, self.radius

    def outline(self, t: float, grow: float = 0.0, n: int = 96) -> List[np.ndarray]:
        angles = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        return [self.center_at(t) + (self.radius + grow) * normals]

    def patch(self, t: float = 0.0, **kw: Any) -> Any:
        from matplotlib import patches
        return patches.Circle(tuple(self.center_at(t)), self.radius, **kw)

    def move_patch(self, patch: Any, t: float) -> None:
        patch.set_center(tuple(self.center_at(t)))

    def translated(self, offset: np.ndarray) -> "Circle":
        return Circle(self.center + offset, self.radius)

    def shape_dict(self) -> dict:
        return {"center": self.center.tolist(), "radius": self.radius}

    @classmethod
    def from_dict(cls, d: dict) -> "Circle":
        motion = read_keys(d, cls.shape, {"center", "radius"}, set())
        return cls(d["center"], d["radius"], **motion)
