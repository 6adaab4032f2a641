"""Tracks of perceived objects across scans: association, a constant-velocity Kalman filter per
track, births and deaths.

Each track's state is (x, y, vx, vy) of its outline's reference point, moved by the
constant-velocity model x+ = F x, F = [[I, dt I], [0, I]], with the discrete white-noise
acceleration Q = q^2 [[dt^4/4 I, dt^3/2 I], [dt^3/2 I, dt^2 I]] (Bar-Shalom, Li & Kirubarajan,
"Estimation with Applications to Tracking and Navigation", 2001, sec. 6.3.2; filterpy's
``Q_discrete_white_noise``), and measured by the
reference point of the object's outline in each scan, z = H x + v, H = [I 0], v ~ N(0, r^2 I). The
filter is filterpy's ``KalmanFilter`` (predict; update in Joseph form) written once for the stack
of tracks (one ``einsum`` per step for all of them instead of one filterpy object per track:
tests/test_perception.py checks it equals filterpy's, step for step).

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
before: one position says nothing of its motion).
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
    ``max_occluded`` [s] (see the module)."""

    gate: float = bounded(0.6, greater_than=0.0)
    position_std: float = bounded(0.03, greater_than=0.0)
    acceleration_std: float = bounded(1.0, at_least=0.0)
    velocity_std: float = bounded(1.0, greater_than=0.0)
    confirm: int = bounded(3, integer=True, at_least=1)
    noise_sigmas: float = bounded(3.0, at_least=0.0)
    max_misses: int = bounded(3, integer=True, at_least=1)
    max_occluded: float = bounded(3.0, at_least=0.0)

    def __post_init__(self):
        check_fields("tracking", self)


def cv_predict(x: np.ndarray, P: np.ndarray, dt: float, q: float):
    """The constant-velocity prediction of states x (T, 4) and covariances P (T, 4, 4)."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    Q = q * q * np.kron(np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]]), np.eye(2))
    return x @ F.T, F @ P @ F.T + Q


def cv_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, r: float):
    """The update of states x (T, 4), covariances P (T, 4, 4) by position measurements z (T, 2)
    of variance r^2 each, in Joseph form (P = (I - K H) P (I - K H)' + K R K')."""
    S = P[:, :2, :2] + r * r * np.eye(2)
    K = np.linalg.solve(S, P[:, :2, :]).transpose(0, 2, 1)  # P H' S^-1, S symmetric
    x = x + np.einsum("tij,tj->ti", K, z - x[:, :2])
    IKH = np.eye(4) - np.concatenate([K, np.zeros((len(K), 4, 2))], axis=2)
    P = IKH @ P @ IKH.transpose(0, 2, 1) + r * r * K @ K.transpose(0, 2, 1)
    return x, P


@dataclass
class Track:
    """One tracked object: its ``id``, the ``outline`` last measured (an obstacle snapshot),
    filtered ``state`` (x, y, vx, vy) and ``covariance`` (4, 4), the time it was born and last
    seen [s], its hits (scans it was seen in) and misses in a row, and ``offset``, how far it has
    been predicted to move since it was last seen."""

    id: int
    outline: Obstacle
    state: np.ndarray
    covariance: np.ndarray
    born: float
    seen: float
    hits: int = 1
    misses: int = 0
    offset: np.ndarray = field(default_factory=lambda: np.zeros(2))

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
    was seen, moved with the track since, with the track's velocity)."""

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
        if T:
            x, P = cv_predict(np.array([k.state for k in self.tracks]),
                              np.array([k.covariance for k in self.tracks]), dt, s.acceleration_std)
            cost = np.hypot(*(x[:, None, :2] - z[None]).transpose(2, 0, 1))
            rows, cols = linear_sum_assignment(np.where(cost <= s.gate, cost, 1e9))
            ok = cost[rows, cols] <= s.gate
            rows, cols = rows[ok], cols[ok]
            if len(rows):
                x[rows], P[rows] = cv_update(x[rows], P[rows], z[cols], r)
            for i, k in enumerate(self.tracks):
                k.state, k.covariance = x[i], P[i]
        else:
            rows = cols = np.zeros(0, dtype=int)
        matched = np.zeros(T, dtype=bool)
        matched[rows] = True
        for i, j in zip(rows.tolist(), cols.tolist()):
            k = self.tracks[i]
            k.outline, k.seen, k.hits, k.misses = objects[j], t, k.hits + 1, 0
            k.offset = np.zeros(2)
        missed = np.flatnonzero(~matched)
        if len(missed):
            seen_free = self._seen_free(scan, np.array([self.tracks[i].position for i in missed]))
            for i, free in zip(missed.tolist(), seen_free):
                k = self.tracks[i]
                k.misses += bool(free)
                k.offset = k.position - k.outline.reference_point
        self.tracks = [k for k in self.tracks if k.misses < s.max_misses and t - k.seen <= s.max_occluded]
        taken = np.zeros(len(objects), dtype=bool)
        taken[cols] = True
        born = np.flatnonzero(~taken).tolist()
        P0 = np.diag([r ** 2] * 2 + [s.velocity_std ** 2] * 2)
        for j in born:
            self.tracks.append(Track(self._next_id, objects[j], np.concatenate([z[j], [0.0, 0.0]]),
                                     P0.copy(), t, t))
            self._next_id += 1
        self.t = t
        return self.tracks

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
        """The tracks as obstacle snapshots: velocity the filtered one once confirmed, else zero;
        ``track_id`` the track's id."""
        out = []
        for k in self.tracks:
            ob = k.outline.translated(k.offset) if np.any(k.offset) else k.outline
            ob.velocity = k.velocity.copy() if k.hits >= self.settings.confirm else np.zeros(2)
            ob.track_id = k.id
            out.append(ob)
        return out
