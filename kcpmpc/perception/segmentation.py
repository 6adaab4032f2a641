"""A range scan's returns split into clusters: the adaptive breakpoint detector.

Consecutive returns belong to one cluster unless they are farther apart than the adaptive
breakpoint distance of Borges & Aldon ("Line extraction in 2D range images for mobile
robotics", J. Intell. Robot. Syst. 40, 2004, eq. 3):

    D_max = r_{i-1} sin(dphi) / sin(lambda - dphi) + k sigma_r,

the largest gap a surface seen at an incidence angle down to ``lambda`` leaves between adjacent
beams (dphi the angular increment; lambda is taken at least 2 dphi for coarse scans), plus ``k``
standard deviations of the range noise, and at least ``min_gap`` (a surface seen at a grazing
angle leaves wide gaps between its returns; a gap narrower than the robot is no passage, so
joining across it is the safe side). A beam
without a return between two returns also breaks the cluster (nothing is assumed about what it
did not see). A scan that covers the whole circle joins its last cluster to its first when they
meet across the seam.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core import LaserScan, bounded, check_fields

__all__ = ["Breakpoints", "Segments", "segment"]


@dataclass(frozen=True)
class Breakpoints:
    """The adaptive breakpoint detector's settings: ``incidence`` lambda [rad] (the shallowest
    incidence angle of a surface still kept in one piece; Borges & Aldon use 10 degrees),
    ``sigmas`` k (range noise standard deviations added to the gap) and ``min_gap`` [m] (the
    smallest gap that separates clusters: below a robot's diameter)."""

    incidence: float = bounded(math.radians(10.0), greater_than=0.0, less_than=math.pi / 2)
    sigmas: float = bounded(3.0, at_least=0.0)
    min_gap: float = bounded(0.25, at_least=0.0)

    def __post_init__(self):
        check_fields("segmentation", self)


@dataclass(frozen=True)
class Segments:
    """A scan's returns in the world frame (k, 2) in beam order, their beam indices (k,),
    cluster labels (k,) (0 .. count - 1, in beam order of each cluster's first return) and
    ranges (k,)."""

    points: np.ndarray
    beams: np.ndarray
    labels: np.ndarray
    count: int
    ranges: np.ndarray


def segment(scan: LaserScan, settings: Breakpoints = Breakpoints()) -> Segments:
    """The clusters of ``scan``'s valid returns (see the module): vectorised over the beams, a
    fixed number of numpy operations per scan whatever its beam and cluster counts."""
    r = scan.ranges
    beams = ((r >= scan.range_min) & (r < scan.range_max)).nonzero()[0]  # LaserScan.valid (NaN, inf: False)
    if len(beams) == 0:
        return Segments(np.zeros((0, 2)), beams, np.zeros(0, dtype=int), 0, np.zeros(0))
    inc = scan.angle_increment
    rv = r[beams]
    a = beams * inc + (scan.angle_min + scan.pose[2])
    points = np.empty((len(beams), 2))
    np.multiply(rv, np.cos(a), out=points[:, 0])
    np.multiply(rv, np.sin(a), out=points[:, 1])
    points += scan.pose[:2]
    reach = math.sin(inc) / math.sin(max(settings.incidence, 2 * inc) - inc)
    slack = settings.sigmas * scan.noise_std
    step = points[1:] - points[:-1]
    limit = np.maximum(rv[:-1] * reach + slack, settings.min_gap)
    breaks = (beams[1:] - beams[:-1] > 1) | (step[:, 0] * step[:, 0] + step[:, 1] * step[:, 1] > limit * limit)
    labels = np.concatenate([[0], breaks.astype(int).cumsum()])
    n = len(r)
    if (labels[-1] > 0 and n * inc >= 2 * math.pi - 1e-9 and beams[0] == 0 and beams[-1] == n - 1
            and math.dist(points[0], points[-1]) <= max(r[n - 1] * reach + slack, settings.min_gap)):
        # the last cluster meets the first across the seam: one cluster, its returns in order
        tail = int(np.searchsorted(labels, labels[-1]))
        order = np.concatenate([np.arange(tail, len(beams)), np.arange(tail)])
        labels[tail:] = 0
        points, beams, labels, rv = points[order], beams[order], labels[order], rv[order]
    return Segments(points, beams, labels, int(labels[-1]) + 1, rv)  # labels run 0, 0, 1, ... in order
