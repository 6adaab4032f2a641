"""Tracks of perceived objects across scans: association, a constant-velocity Kalman filter per
track, births and deaths.

Each track's state is (x, y, vx, vy) of its outline's reference point, moved by the
constant-velocity model x+ = F x, F = [[I, dt I], [0, I]], with the discrete white-noise
acceleration Q = q^2 [[dt^4/4 I, dt^3/2 I], [dt^3/2 I, dt^2 I]] (Bar-Shalom, Li & Kirubarajan,
"Estimation with Applications to Tracking and Navigation", 2001, sec. 6.3.2; filterpy's
``Q_discrete_white_noise``), and measured by the
reference point of the object's outline in each scan, z = H x + v, H = [I 0], v ~ N(0, r^2 I). The
filter is filterpy's ``KalmanFilter`` (predict; update, whose Joseph form equals P - K S K' for
the optimal gain) written once for the stack of tracks (see below).

Association: the Hungarian assignment (``scipy.optimize.linear_sum_assignment``) of the scan's
objects to the tracks' predicted positions by Euclidean distance, pairs farther than ``gate``
refused. An unassigned object is a **birth** (velocity zero with variance ``velocity_std^2``); a
track without an object is **missed** only when the scan could have seen it (its predicted
position within the field of view and range, the beam towards it passing beyond it or returning
nothing): a track behind something else, or out of view, is kept (what is not seen is not assumed
free; a moving track where it is predicted, a static one where it was seen) for at most
``max_occluded`` seconds; a track missed ``max_misses``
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
from functools import lru_cache
from typing import List, Sequence, Tuple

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


@lru_cache(maxsize=16)
def _transition(dt: float, q: float) -> Tuple[np.ndarray, np.ndarray]:
    """F and Q of the constant-velocity model (see the module) for step ``dt`` and noise ``q``."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    a, b, c = q * q * dt ** 4 / 4, q * q * dt ** 3 / 2, q * q * dt ** 2
    return F, np.array([[a, 0, b, 0], [0, a, 0, b], [b, 0, c, 0], [0, b, 0, c]])


def cv_predict(x: np.ndarray, P: np.ndarray, dt: float, q: float):
    """The constant-velocity prediction of states x (T, 4) and covariances P (T, 4, 4)."""
    F, Q = _transition(float(dt), float(q))
    return x @ F.T, F @ P @ F.T + Q


def cv_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, r: float):
    """The update of states x (T, 4), covariances P (T, 4, 4) by position measurements z (T, 2)
    of variance r^2 each: the gain K = P H' S^-1 with the innovation covariance S = H P H' + R
    (2 x 2, inverted in closed form), and P - K S K' = P - K H P, which equals the Joseph form
    (I - K H) P (I - K H)' + K R K' for this (optimal) gain, symmetrised."""
    sa, sb, sd = P[:, 0, 0] + r * r, P[:, 0, 1], P[:, 1, 1] + r * r
    Sinv = np.empty((len(P), 2, 2))
    Sinv[:, 0, 0], Sinv[:, 0, 1], Sinv[:, 1, 0], Sinv[:, 1, 1] = sd, -sb, -sb, sa
    Sinv /= (sa * sd - sb * sb)[:, None, None]
    K = P[:, :, :2] @ Sinv  # P H' S^-1 (T, 4, 2)
    x = x + (K @ (z - x[:, :2])[:, :, None])[:, :, 0]
    P = P - K @ P[:, :2, :]
    return x, 0.5 * (P + P.transpose(0, 2, 1))


@dataclass
class Track:
    """One tracked object, a snapshot of the tracker's arrays: its ``id``, the ``outline`` last
    measured (an obstacle snapshot), filtered ``state`` (x, y, vx, vy) and ``covariance``
    (4, 4), the time it was born and last seen [s], its hits (scans it was seen in) and misses in
    a row, ``offset``, how far it has been predicted to move since it was last seen, ``anchor``
    its first measured position, ``displaced`` whether it has since moved beyond what a change of
    view explains and ``moving`` whether its velocity is reported (see the module)."""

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


#: the tracker's per-track arrays besides the state and covariance: name, dtype, trailing shape
_COLUMNS = (("ids", int, ()), ("born", float, ()), ("seen", float, ()), ("hits", int, ()),
            ("misses", int, ()), ("offset", float, (2,)), ("anchor", float, (2,)),
            ("reference", float, (2,)), ("radius", float, ()), ("displaced", bool, ()),
            ("moving", bool, ()))


class Tracker:
    """Tracks of the objects of successive scans (see the module): ``update(scan, objects)``
    once per scan, then ``obstacles()`` are the tracks as obstacle snapshots (the outline where it
    was seen, moved with the track since, with the track's reported velocity). The tracks live
    in stacked arrays (states (T, 4), covariances (T, 4, 4), one array per field of ``Track``),
    each step a fixed number of array operations whatever the number of tracks; ``tracks``
    builds ``Track`` snapshots of them."""

    def __init__(self, settings: TrackerSettings = TrackerSettings()):
        if not isinstance(settings, TrackerSettings):
            raise ValueError(f"tracking: must be a TrackerSettings, got {settings!r}")
        self.settings = settings
        self.reset()

    def reset(self) -> None:
        self.t = -math.inf
        self._next_id = 0
        self._x, self._P = np.zeros((0, 4)), np.zeros((0, 4, 4))
        self._col = {name: np.zeros((0, *shape), dtype=dtype) for name, dtype, shape in _COLUMNS}
        self._outlines: List[Obstacle] = []

    @property
    def count(self) -> int:
        """The number of tracks."""
        return len(self._outlines)

    @property
    def tracks(self) -> List[Track]:
        """The tracks as ``Track`` snapshots (copies of the arrays' rows)."""
        c = self._col
        return [Track(int(c["ids"][i]), ob, self._x[i].copy(), self._P[i].copy(), float(c["born"][i]),
                      float(c["seen"][i]), int(c["hits"][i]), int(c["misses"][i]), c["offset"][i].copy(),
                      c["anchor"][i].copy(), bool(c["displaced"][i]), bool(c["moving"][i]))
                for i, ob in enumerate(self._outlines)]

    def update(self, scan: LaserScan, objects: Sequence[Obstacle]) -> None:
        """Advance the tracks to ``scan.t`` and update them with ``objects`` (perceived in ``scan``)."""
        s, t = self.settings, float(scan.t)
        r = math.hypot(s.position_std, s.noise_sigmas * scan.noise_std)
        z = np.array([o.reference_point for o in objects], dtype=float).reshape(-1, 2)
        radii = np.array([o.bounding[1] for o in objects], dtype=float)
        T, c = self.count, self._col
        rows = cols = np.zeros(0, dtype=int)
        if T:
            x, P = cv_predict(self._x, self._P, max(t - self.t, 0.0), s.acceleration_std)
            if len(z):
                d = x[:, None, :2] - z
                cost = np.hypot(d[..., 0], d[..., 1])
                rows, cols = linear_sum_assignment(np.where(cost <= s.gate, cost, 1e9))
                ok = cost[rows, cols] <= s.gate
                if not ok.all():
                    rows, cols = rows[ok], cols[ok]
            if len(rows) == T:   # every track matched (the rows are 0 .. T - 1 in order)
                x, P = cv_update(x, P, z[cols], r)
                self._outlines = [objects[j] for j in cols.tolist()]
                c["seen"].fill(t)
                c["misses"].fill(0)
                c["offset"].fill(0.0)
                c["hits"] += 1
                c["reference"], c["radius"] = z[cols], radii[cols]
            elif len(rows):
                x[rows], P[rows] = cv_update(x[rows], P[rows], z[cols], r)
                for i, j in zip(rows.tolist(), cols.tolist()):
                    self._outlines[i] = objects[j]
                c["seen"][rows], c["misses"][rows], c["offset"][rows] = t, 0, 0.0
                c["hits"][rows] += 1
                c["reference"][rows], c["radius"][rows] = z[cols], radii[cols]
            self._x, self._P = x, P
            if len(rows) < T:
                missed = np.ones(T, dtype=bool)
                missed[rows] = False
                missed = np.flatnonzero(missed)
                c["misses"][missed] += self._seen_free(scan, x[missed, :2])
                c["offset"][missed] = x[missed, :2] - c["reference"][missed]
            self._gate(r)
            if len(rows) < T:   # a track not seen now may die (a seen one has no misses)
                alive = (c["misses"] < s.max_misses) & (t - c["seen"] <= s.max_occluded)
                if not alive.all():
                    self._keep(alive)
        if len(cols) < len(objects):
            taken = np.zeros(len(objects), dtype=bool)
            taken[cols] = True
            self._births(np.flatnonzero(~taken), objects, z, radii, t, r)
        self.t = t

    def _births(self, new: np.ndarray, objects: Sequence[Obstacle], z: np.ndarray, radii: np.ndarray,
                t: float, r: float) -> None:
        """Tracks born of ``objects[new]``: at their reference points z, velocity zero with
        variance ``velocity_std^2``."""
        n = len(new)
        x = np.zeros((n, 4))
        x[:, :2] = z[new]
        P = np.zeros((n, 4, 4))
        P[:, [0, 1], [0, 1]] = r * r
        P[:, [2, 3], [2, 3]] = self.settings.velocity_std ** 2
        born = {"ids": np.arange(self._next_id, self._next_id + n), "born": np.full(n, t), "seen": np.full(n, t),
                "hits": np.ones(n, dtype=int), "misses": np.zeros(n, dtype=int), "offset": np.zeros((n, 2)),
                "anchor": z[new], "reference": z[new], "radius": radii[new],
                "displaced": np.zeros(n, dtype=bool), "moving": np.zeros(n, dtype=bool)}
        self._x, self._P = np.concatenate([self._x, x]), np.concatenate([self._P, P])
        self._col = {name: np.concatenate([self._col[name], born[name]]) for name in self._col}
        self._outlines += [objects[j] for j in new.tolist()]
        self._next_id += n

    def _keep(self, alive: np.ndarray) -> None:
        """Only the tracks where ``alive``: the others die."""
        self._x, self._P = self._x[alive], self._P[alive]
        self._col = {name: a[alive] for name, a in self._col.items()}
        self._outlines = [ob for ob, keep in zip(self._outlines, alive.tolist()) if keep]

    def _gate(self, r: float) -> None:
        """Each track's ``displaced`` and ``moving`` (see the module) from the filtered states and
        covariances."""
        s, c, x, P = self.settings, self._col, self._x, self._P
        confirmed = c["hits"] >= s.confirm
        if s.motion_confidence == 0:
            c["moving"] = confirmed
            return
        chi2 = -2.0 * math.log1p(-s.motion_confidence)  # the chi-square quantile of 2 degrees of freedom
        vx, vy = x[:, 2], x[:, 3]
        a, b, d = P[:, 2, 2], P[:, 2, 3], P[:, 3, 3]
        fast = d * vx * vx - 2 * b * vx * vy + a * vy * vy > chi2 * (a * d - b * b)
        moved = x[:, :2] - c["anchor"]
        # beyond the noise and the outline: a change of view cannot explain it (sticky)
        c["displaced"] |= np.add.reduce(moved * moved, axis=1) > (c["radius"] + math.sqrt(chi2) * r) ** 2
        c["moving"] = confirmed & (c["displaced"] | fast)

    def _seen_free(self, scan: LaserScan, p: np.ndarray) -> np.ndarray:
        """Whether the scan saw past each point p (T, 2): within its field of view and range, and
        the beam towards it returned beyond it or not at all."""
        d = p - scan.pose[:2]
        rho = np.hypot(d[:, 0], d[:, 1])
        bearing = np.arctan2(d[:, 1], d[:, 0]) - scan.pose[2] - scan.angle_min
        beam = np.round(np.mod(bearing, 2 * np.pi) / scan.angle_increment).astype(int) % round(
            2 * np.pi / scan.angle_increment)  # a full turn is beam 0
        inside = (beam < len(scan.ranges)) & (rho < scan.range_max)
        rb = scan.ranges[np.minimum(beam, len(scan.ranges) - 1)]
        returned = (rb >= scan.range_min) & (rb < scan.range_max)  # LaserScan.valid of those beams
        beyond = ~returned | (rb > rho + self.settings.gate)
        return inside & beyond

    def obstacles(self, moving_only: bool = False) -> List[Obstacle]:
        """The tracks as obstacle snapshots: velocity the filtered one when the track is
        ``moving``, else zero; ``track_id`` the track's id. A moving track not seen in the last
        scan is its outline moved by ``offset`` (where the filter predicts it); any other track
        is its outline where it was last seen (a static object stays where it was seen).
        ``moving_only``: only the moving tracks (a map of the scans holds the static ones)."""
        c = self._col
        moving = c["moving"]
        velocity = np.where(moving[:, None], self._x[:, 2:], 0.0)
        moved = (moving & (c["seen"] != self.t)).tolist()
        out = []
        for i, (ob, k, move) in enumerate(zip(self._outlines, c["ids"].tolist(), moved)):
            if moving_only and not moving[i]:
                continue
            if move:
                ob = ob.translated(c["offset"][i])
            ob.velocity, ob.track_id = velocity[i], k
            out.append(ob)
        return out
