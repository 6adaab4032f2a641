"""Tracks of perceived objects across scans: association, a constant-velocity Kalman filter per
track, births and deaths.

Each track's state is (x, y, vx, vy) of its outline's reference point, moved by the
constant-velocity model x+ = F x, F = [[I, dt I], [0, I]], with the discrete white-noise
acceleration Q = q^2 [[dt^4/4 I, dt^3/2 I], [dt^3/2 I, dt^2 I]] (Bar-Shalom, Li & Kirubarajan,
"Estimation with Applications to Tracking and Navigation", 2001, sec. 6.3.2; filterpy's
``Q_discrete_white_noise``), and measured by the
reference point of the object's outline in each scan, z = H x + v, H = [I 0], v ~ N(0, r^2 I). The
filter is filterpy's ``KalmanFilter`` (predict; update in Joseph form) written once for the stack
of tracks (see below).

Association: the Hungarian assignment (``scipy.optimize.linear_sum_assignment``) of the scan's
objects to the tracks' predicted positions by Euclidean distance, pairs farther than ``gate``
refused. An unassigned object is a **birth** (velocity zero with variance ``velocity_std^2``); a
track without an object is **missed** only when the scan could have seen it (its predicted
position within the field of view and range, the beam towards it passing beyond it or returning
nothing): a track behind something else, or out of view, is kept as it is predicted (what is not
seen is not assumed free) for at most ``max_occluded`` seconds; a track missed ``max_misses``
times in a row is a **death**. The measurement std is r = sqrt(position_std^2 + (noise_sigmas
sigma_r)^2) with sigma_r the scan's range noise (an outline's reference point moves with the noise
up to the outline's inflation). A track's velocity is reported once it has ``confirm`` hits (zero
before: one position says nothing of its motion) and only while its motion is significant.

The significance gate. The reference point measured is that of the *visible* outline, and what
is visible of a static object changes as the sensor moves round it: its reference point drifts,
and the filter reads the drift as a velocity. The drift is bounded by the object's size (the visible outline lies within the object
grown by the assumed depth), a real motion is not. So a confirmed track is **moving**, its
filtered velocity reported, when either

* its velocity is significant against its own covariance: the chi-square test
  v' P_v^-1 v > chi2_2(c) (the quantile of 2 degrees of freedom at ``motion_confidence`` c,
  -2 ln(1 - c)): a fast mover, at once; or
* it is **displaced**: its filtered position has moved from where it was first measured by more
  than its outline's bounding radius plus sqrt(chi2_2(c)) r: a slower mover, once it has gone
  farther than a change of view can move the reference point (sticky: it stays displaced);

otherwise its velocity is reported as zero (the filter's state is kept as it is). The
Kalman filter is one stacked filter over all tracks (numpy, a few operations per scan
whatever the number of tracks) rather than one filterpy object per track: filterpy's
``KalmanFilter`` is written for one state, and a Python object per track costs per-track calls
every scan; tests/test_perception.py checks the stacked filter equals filterpy's step for step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..core import LaserScan, bounded, check_fields
from ..world import Obstacle

__all__ = ["TrackerSettings", "Track", "Tracker", "cv_predict", "cv_update"]


@dataclass(frozen=True)
class TrackerSettings:
    """``gate`` [m], ``position_std`` [m] (the noise-free part of r: of an outline's reference point between scans: view
    changes move it more than the range noise), ``acceleration_std`` q [m/s^2], ``velocity_std``
    [m/s] (a birth's), ``confirm`` hits before a velocity is reported, ``noise_sigmas`` the range
    noise stds added to r, ``max_misses`` in a row,
    ``max_occluded`` [s], ``motion_confidence`` the level of the motion tests (0: every
    confirmed track's velocity is reported; see the module)."""

    gate: float = bounded(0.6, greater_than=0.0)
    position_std: float = bounded(0.03, greater_than=0.0)
    acceleration_std: float = bounded(1.0, at_least=0.0)
    velocity_std: float = bounded(1.0, greater_than=0.0)
    confirm: int = bounded(3, integer=True, at_least=1)
    noise_sigmas: float = bounded(3.0, at_least=0.0)
    max_misses: int = bounded(3, integer=True, at_least=1)
    max_occluded: float = bounded(3.0, at_least=0.0)
    motion_confidence: float = bounded(0.99, at_least=0.0, less_than=1.0)

    def __post_init__(self):
        check_fields("tracking", self)


def cv_predict(x: np.ndarray, P: np.ndarray, dt: float, q: float):
    """The constant-velocity prediction of states x (T, 4) and covariances P (T, 4, 4)."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    a, b, c = q * q * dt ** 4 / 4, q * q * dt ** 3 / 2, q * q * dt ** 2
    Q = np.array([[a, 0, b, 0], [0, a, 0, b], [b, 0, c, 0], [0, b, 0, c]])
    return x @ F.T, F @ P @ F.T + Q


def cv_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, r: float):
    """The update of states x (T, 4), covariances P (T, 4, 4) by position measurements z (T, 2)
    of variance r^2 each, in Joseph form (P = (I - K H) P (I - K H)' + K R K'); the innovation
    covariance S = H P H' + R is 2 x 2, inverted in closed form."""
    sa, sb, sd = P[:, 0, 0] + r * r, P[:, 0, 1], P[:, 1, 1] + r * r
    Sinv = np.empty((len(P), 2, 2))
    Sinv[:, 0, 0], Sinv[:, 0, 1], Sinv[:, 1, 0], Sinv[:, 1, 1] = sd, -sb, -sb, sa
    Sinv /= (sa * sd - sb * sb)[:, None, None]
    K = P[:, :, :2] @ Sinv  # P H' S^-1 (T, 4, 2)
    x = x + (K @ (z - x[:, :2])[:, :, None])[:, :, 0]
    IKH = np.zeros(P.shape)
    IKH[:, :, :2] = -K
    IKH[:, [0, 1, 2, 3], [0, 1, 2, 3]] += 1.0
    P = IKH @ P @ IKH.transpose(0, 2, 1) + r * r * K @ K.transpose(0, 2, 1)
    return x, P


@dataclass
class Track:
    """One tracked object: its ``id``, the ``outline`` last measured (an obstacle snapshot),
    filtered ``state`` (x, y, vx, vy) and ``covariance`` (4, 4), the time it was born and last
    seen [s], its hits (scans it was seen in) and misses in a row, ``offset``, how far it has
    been predicted to move since it was last seen, ``anchor`` its first measured position,
    ``displaced`` whether it has since moved beyond what a change of view explains and
    ``moving`` whether its velocity is reported (see the module)."""

    id: int
    outline: Obstacle
    state: np.ndarray
    covariance: np.ndarray
    born: float
    seen: float
    hits: int = 1
    misses: int = 0
    offset: np.ndarray = field(default_factory=lambda: np.zeros(2))
    anchor: np.ndarray = field(default_factory=lambda: np.zeros(2))
    displaced: bool = False
    moving: bool = False

    @property
    def position(self) -> np.ndarray:
        return self.state[:2]

    @property
    def velocity(self) -> np.ndarray:
        return self.state[2:]

    def age(self, t: float) -> float:
        """Seconds since the track's birth."""
        return t - self.born


class Tracker:
    """Tracks of the objects of successive scans (see the module): ``update(scan, objects)``
    once per scan, then ``obstacles()`` are the tracks as obstacle snapshots (the outline where it
    was seen, moved with the track since, with the track's reported velocity)."""

    def __init__(self, settings: TrackerSettings = TrackerSettings()):
        if not isinstance(settings, TrackerSettings):
            raise ValueError(f"tracking: must be a TrackerSettings, got {settings!r}")
        self.settings = settings
        self.reset()

    def reset(self) -> None:
        self.tracks: List[Track] = []
        self.t = -math.inf
        self._next_id = 0

    def update(self, scan: LaserScan, objects: Sequence[Obstacle]) -> List[Track]:
        """Advance the tracks to ``scan.t`` and update them with ``objects`` (perceived in ``scan``)."""
        s, t = self.settings, float(scan.t)
        r = math.hypot(s.position_std, s.noise_sigmas * scan.noise_std)
        dt = max(t - self.t, 0.0) if self.tracks else 0.0
        z = np.array([o.reference_point for o in objects], dtype=float).reshape(-1, 2)
        T = len(self.tracks)
        rows = cols = np.zeros(0, dtype=int)
        if T:
            x, P = cv_predict(np.array([k.state for k in self.tracks]),
                              np.array([k.covariance for k in self.tracks]), dt, s.acceleration_std)
            if len(z):
                d = x[:, None, :2] - z[None]
                cost = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
                rows, cols = linear_sum_assignment(np.where(cost <= s.gate, cost, 1e9))
                ok = cost[rows, cols] <= s.gate
                rows, cols = rows[ok], cols[ok]
            if len(rows):
                x[rows], P[rows] = cv_update(x[rows], P[rows], z[cols], r)
            for i, k in enumerate(self.tracks):
                k.state, k.covariance = x[i], P[i]
            matched = np.zeros(T, dtype=bool)
            matched[rows] = True
            for i, j in zip(rows.tolist(), cols.tolist()):
                k = self.tracks[i]
                k.outline, k.seen, k.hits, k.misses = objects[j], t, k.hits + 1, 0
                k.offset = np.zeros(2)
            missed = (~matched).nonzero()[0]
            if len(missed):
                seen_free = self._seen_free(scan, x[missed, :2])
                for i, free in zip(missed.tolist(), seen_free.tolist()):
                    k = self.tracks[i]
                    k.misses += free
                    k.offset = k.position - k.outline.reference_point
            self._gate(x, P, r)
            self.tracks = [k for k in self.tracks if k.misses < s.max_misses and t - k.seen <= s.max_occluded]
        taken = np.zeros(len(objects), dtype=bool)
        taken[cols] = True
        for j in (~taken).nonzero()[0].tolist():
            P0 = np.zeros((4, 4))
            P0[0, 0] = P0[1, 1] = r * r
            P0[2, 2] = P0[3, 3] = s.velocity_std ** 2
            self.tracks.append(Track(self._next_id, objects[j], np.array([z[j, 0], z[j, 1], 0.0, 0.0]),
                                     P0, t, t, anchor=z[j].copy()))
            self._next_id += 1
        self.t = t
        return self.tracks

    def _gate(self, x: np.ndarray, P: np.ndarray, r: float) -> None:
        """Each track's ``displaced`` and ``moving`` (see the module) from the filtered states x
        (T, 4) and covariances P (T, 4, 4) of ``self.tracks``."""
        s = self.settings
        if s.motion_confidence == 0:
            for k in self.tracks:
                k.moving = k.hits >= s.confirm
            return
        chi2 = -2.0 * math.log1p(-s.motion_confidence)  # the chi-square quantile of 2 degrees of freedom
        vx, vy = x[:, 2], x[:, 3]
        a, b, d = P[:, 2, 2], P[:, 2, 3], P[:, 3, 3]
        significant = (d * vx * vx - 2 * b * vx * vy + a * vy * vy > chi2 * (a * d - b * b)).tolist()
        moved = x[:, :2] - np.array([k.anchor for k in self.tracks])
        far = (moved[:, 0] ** 2 + moved[:, 1] ** 2).tolist()
        noise = math.sqrt(chi2) * r
        for k, fast, m2 in zip(self.tracks, significant, far):
            if not k.displaced and m2 > noise * noise:  # beyond the noise: beyond the outline too?
                k.displaced = m2 > (k.outline.bounding[1] + noise) ** 2
            k.moving = k.hits >= s.confirm and (k.displaced or fast)

    def _seen_free(self, scan: LaserScan, p: np.ndarray) -> np.ndarray:
        """Whether the scan saw past each point p (T, 2): within its field of view and range, and
        the beam towards it returned beyond it or not at all."""
        d = p - scan.pose[:2]
        rho = np.hypot(d[:, 0], d[:, 1])
        bearing = np.arctan2(d[:, 1], d[:, 0]) - scan.pose[2] - scan.angle_min
        beam = np.round(np.mod(bearing, 2 * np.pi) / scan.angle_increment).astype(int)
        beam = np.where(beam == round(2 * np.pi / scan.angle_increment), 0, beam)
        inside = (beam < len(scan.ranges)) & (rho < scan.range_max)
        b = np.minimum(beam, len(scan.ranges) - 1)
        beyond = ~scan.valid[b] | (scan.ranges[b] > rho + self.settings.gate)
        return inside & beyond

    def obstacles(self) -> List[Obstacle]:
        """The tracks as obstacle snapshots: velocity the filtered one when the track is
        ``moving``, else zero; ``track_id`` the track's id."""
        out = []
        for k in self.tracks:
            ob = k.outline if k.seen == self.t else k.outline.translated(k.offset)
            ob.velocity = k.velocity.copy() if k.moving else np.zeros(2)
            ob.track_id = k.id
            out.append(ob)
        return out
