"""The workspace: the box the robot's position must stay in."""
from __future__ import annotations

from typing import Any, Tuple

import numpy as np
from numpy.typing import ArrayLike

from ...core import check_vector
from .base import as_points

__all__ = ["Workspace"]


class Workspace:
    """The box lower <= p <= upper the position must stay in (a safety constraint)."""

    def __init__(self, lower: ArrayLike, upper: ArrayLike):
        self.lower = check_vector("lower", lower, 2)
        self.upper = check_vector("upper", upper, 2)
        if np.any(self.lower >= self.upper):
            i = int(np.argmax(self.lower >= self.upper))
            raise ValueError(f"lower: must be < upper component by component, got "
                             f"lower[{i}] = {self.lower[i]:g} >= upper[{i}] = {self.upper[i]:g}")

    def signed_distance(self, p: Any, radius: float = 0.0) -> Any:
        """Exact signed distance to the boundary: positive inside, negative outside, minus radius."""
        p, single = as_points(p)
        slack = np.minimum(p - self.lower, self.upper - p)
        inside = np.min(slack, axis=-1)
        outside = -np.linalg.norm(np.minimum(slack, 0.0), axis=-1)
        d = np.where(inside >= 0.0, inside, outside) - radius
        return float(d) if single else d

    def halfspaces(self, radius: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
        """Rows a'p + c >= 0 (A (4, 2), c (4,)), unit a, exactly the box shrunk by ``radius``."""
        A = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
        c = np.concatenate([-self.lower, self.upper]) - radius
        return A, c

    def to_dict(self) -> dict:
        return {"lower": self.lower.tolist(), "upper": self.upper.tolist()}

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Workspace) and self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"Workspace(lower={self.lower.tolist()}, upper={self.upper.tolist()})"
