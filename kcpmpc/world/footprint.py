"""A robot's footprint: the rectangle of its body, and the discs that cover it for the MPC.

A disc robot keeps clear of an obstacle when its centre keeps its radius from it: one signed
distance per obstacle. A long robot (a car) seen as the smallest disc about its state point
containing its body needs far more room than its body does (IR-SIM's 4.6 x 1.6 m car: a 3.9 m
disc about its rear axle). The standard remedy (the vehicle's covering circles of Ziegler,
Bender, Dang and Stiller 2014, "Trajectory planning for Bertha") covers the rectangle of length
L and width W by ``n`` equal discs whose centres lie on its long axis, at the middles of n equal
slices of it, each of radius

    r = sqrt((L / (2 n))^2 + (W / 2)^2)

(the half diagonal of a slice, so each slice lies in its disc and the union of the discs covers
the rectangle). Each disc's centre is a function of the pose: c_i = p + a_i (cos th, sin th),
a_i the offset of slice i's middle along the heading from the state point p. A clearance of
every disc (signed distance of c_i >= r) implies the rectangle's clearance, since the rectangle
lies in the union of the discs.

``disc_centres`` is that one definition, written in arithmetic that numpy arrays and CasADi
symbols share (the MPC's rows, the planner's checks and the tests use it alike).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, List, Optional

import numpy as np
from numpy.typing import ArrayLike

from ..core import check_number

__all__ = ["Footprint", "disc_centres"]

#: the default number of discs: the fewest whose radius is at most this times the half width
RADIUS_OVER_HALF_WIDTH = 1.25


def disc_centres(position: Any, direction: Any, offsets: ArrayLike) -> List[Any]:
    """The covering discs' centres p + a_i d for the offsets a_i along the heading's unit vector
    d = (cos th, sin th): numpy arrays (..., 2) broadcast, CasADi columns (2,) alike."""
    return [position + float(a) * direction for a in np.asarray(offsets, dtype=float).ravel()]


@dataclass(frozen=True)
class Footprint:
    """A rectangle body of ``length`` along the heading and ``width`` across it, its centre
    ``offset`` ahead of the state point along the heading (a car about its rear axle: half its
    wheelbase for IR-SIM's ``acker`` rectangle), covered by ``count`` discs (None: the fewest
    whose radius is at most 1.25 times the half width, ceil(L / (0.75 W)))."""

    length: float
    width: float
    offset: float = 0.0
    count: Optional[int] = None

    def __post_init__(self):
        object.__setattr__(self, "length", check_number("footprint.length", self.length, greater_than=0))
        object.__setattr__(self, "width", check_number("footprint.width", self.width, greater_than=0))
        object.__setattr__(self, "offset", check_number("footprint.offset", self.offset))
        if self.count is None:
            ratio = math.sqrt(RADIUS_OVER_HALF_WIDTH ** 2 - 1.0)
            n = max(1, math.ceil(self.length / (2.0 * ratio * self.width / 2.0) - 1e-9))
            object.__setattr__(self, "count", n)
        object.__setattr__(self, "count", check_number("footprint.count", self.count, integer=True,
                                                       at_least=1))

    @property
    def offsets(self) -> np.ndarray:
        """(n,) the discs' centres along the heading from the state point [m]."""
        n = int(self.count or 1)
        return self.offset + self.length * ((np.arange(n) + 0.5) / n - 0.5)

    @property
    def disc_radius(self) -> float:
        """The discs' common radius sqrt((L / 2n)^2 + (W / 2)^2) [m]."""
        return float(math.hypot(self.length / (2 * int(self.count or 1)), self.width / 2))

    @property
    def bounding_radius(self) -> float:
        """The smallest disc about the state point containing the rectangle [m]."""
        return float(math.hypot(abs(self.offset) + self.length / 2, self.width / 2))

    @property
    def turns(self) -> bool:
        """Whether a disc's centre moves with the heading (any offset not zero)."""
        return bool(np.any(self.offsets != 0.0))

    def centres(self, poses: np.ndarray) -> np.ndarray:
        """(..., n, 2) the discs' centres at poses (..., 3) = (x, y, heading)."""
        poses = np.asarray(poses, dtype=float)
        d = np.stack([np.cos(poses[..., 2]), np.sin(poses[..., 2])], axis=-1)
        return np.stack(disc_centres(poses[..., :2], d, self.offsets), axis=-2)

    def outline(self, pose: ArrayLike) -> np.ndarray:
        """(4, 2) the rectangle's corners at ``pose`` (x, y, heading), counter-clockwise."""
        x, y, th = (float(v) for v in np.asarray(pose, dtype=float).ravel()[:3])
        a = self.offset + np.array([-1, 1, 1, -1]) * self.length / 2
        b = np.array([-1, -1, 1, 1]) * self.width / 2
        c, s = math.cos(th), math.sin(th)
        return np.stack([x + c * a - s * b, y + s * a + c * b], axis=-1)

    def to_dict(self) -> dict:
        return {"length": self.length, "width": self.width, "offset": self.offset, "count": self.count}
