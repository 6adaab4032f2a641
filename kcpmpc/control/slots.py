"""The MPC's obstacle slots and the obstacle part of its parameter vector, written every step.

The problem (``kcpmpc.control.problem``) has ``SlotGroup`` slots per obstacle kind; ``ObstacleSlots``
fills them: with every obstacle in a slot of its own the parameters are written once and each step
writes only the translations and region radii; with more obstacles than slots, or a varying list
(what a sensor perceives now), each step takes the nearest obstacles of each kind. The obstacles'
motion over the horizon is computed in one place (the measured velocity, the built motion model or
a forecast's positions and regions), which the fallback's clearance check uses too (``distance``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, List, Optional, Sequence, Tuple

import numpy as np

from ..world import ObstacleSet, anchor_points, kind_index, obstacle_kind
from .problem import SlotGroup

__all__ = ["ObstacleSlots"]


@dataclass(frozen=True)
class _Slots:
    """The MPC's slots of one kind: the problem's ``group``, the obstacles' positions in the MPC's
    list (``index``), their parameters (M, n) for the group's size and anchors (M, 2), and an
    empty slot's parameters and translation."""

    group: SlotGroup
    index: np.ndarray
    params: np.ndarray
    anchors: np.ndarray
    inert_params: np.ndarray
    inert_move: np.ndarray

    def padded(self, params: np.ndarray, moves: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """The group's parameter vector from the slotted obstacles' parameters (k, n),
        translations (N, k, 2) and region radii (N, k), the slots beyond them filled with inert
        obstacles (radius 0)."""
        K, N = self.group.count, moves.shape[0]
        out = np.empty(K * (len(self.inert_params) + 3 * N))
        self.write(out, params, moves, radii)
        return out

    def write(self, out: np.ndarray, params: np.ndarray, moves: np.ndarray, radii: np.ndarray) -> None:
        """``padded`` written into ``out`` (the group's part of the parameter vector) in place."""
        K, k, N = self.group.count, len(params), moves.shape[0]
        n_f = K * len(self.inert_params)
        f = out[:n_f].reshape(K, -1)
        f[k:] = self.inert_params
        f[:k] = params
        m = out[n_f:n_f + 2 * N * K].reshape(N, K, 2)
        m[:, k:] = self.inert_move
        m[:, :k] = moves
        r = out[n_f + 2 * N * K:].reshape(N, K)
        r[:, k:] = 0.0
        r[:, :k] = radii


class ObstacleSlots:
    """The obstacle slots of one MPC: ``obstacles`` (the built list, its ``ObstacleSet``), at most
    ``obstacle_slots`` slots per kind and at least ``min_slots`` (``MPCSettings``), over a horizon of
    ``N`` steps at times ``lead`` (dt * (1..N)); ``pos`` indexes the position in the state.
    ``attach`` gives it the parameter vector's obstacle part; ``write`` fills it each step."""

    def __init__(self, obstacles: List, obstacle_set: ObstacleSet, obstacle_slots: int, min_slots: dict,
                 N: int, lead: np.ndarray, pos: Any):
        self.obstacles, self.obstacle_set = obstacles, obstacle_set
        self._most, self._least = obstacle_slots, min_slots
        self.N, self._lead, self._pos = N, lead, pos
        self._setup()
        self._static = not any(ob.moving for ob in self.obstacles)
        self._forecast: Optional[Tuple[np.ndarray, np.ndarray]] = None
        self._no_radii = np.zeros((N, len(self.obstacles)))
        self._centres = self.obstacle_set.reference_points
        self._measured_set: Tuple[Optional[Sequence], ObstacleSet] = (None, ObstacleSet([]))
        self._measured_list: Tuple[Optional[Sequence], Any] = (None, None)   # ``_measured``
        self._slots_rewritten = False

    @property
    def groups(self) -> List[SlotGroup]:
        """The problem's slot groups (kind, count, size), one per kind."""
        return [s.group for s in self._slots]

    def attach(self, theta: np.ndarray, at: slice) -> None:
        """Write into ``theta[at]`` (the parameter vector's obstacle part) from now on; fixed slots
        get their parameters and inert slots written once."""
        self._theta_buf, self._at = theta, at
        self._slots_rewritten = False
        if self._fixed_slots:
            self._fixed_views()

    def new_step(self) -> None:
        """Forget the measured list's caches (a list may change between steps, in place too)."""
        self._measured_set, self._measured_list = (None, self._measured_set[1]), (None, None)

    def write(self, x: np.ndarray, t: float, obstacles: Optional[Sequence], plan: Optional[np.ndarray]) -> None:
        """The obstacle part of the parameters at state ``x`` and time ``t`` from the measured
        ``obstacles`` (None: the built ones and their motion model), the slots' nearest obstacles
        chosen along the previous ``plan`` (positions (N, 2); None: none yet)."""
        if self._fixed_slots and not self._varying(obstacles):
            if self._slots_rewritten:  # a varying list's step wrote the slots' parameters
                self._fixed_views()
            self._move_fixed_slots(t, obstacles)
        else:
            self._obstacle_params(x, t, obstacles, self._theta_buf[self._at], plan)
            self._slots_rewritten = self._fixed_slots

    def distance(self, positions: np.ndarray, t: float, obstacles: Optional[Sequence]) -> np.ndarray:
        """Signed distance of points ``positions`` (..., n, 2) at the plan's steps 1..n to the
        obstacles where the constraints put them then (``_predicted_moves``), each less its region
        radius: (..., n); every candidate, step and obstacle of a kind in one evaluation of the
        kind's ``stacked_distance``."""
        varying = self._varying(obstacles)
        _, moves, radii = self._predicted_moves(t, obstacles, varying)
        # a varying list is packed where measured (its displacement now is 0)
        groups = self._measured_obstacles(obstacles).groups if varying else self.obstacle_set.groups
        n = positions.shape[-2]
        d = np.full(positions.shape[:-1], np.inf)
        for g in groups:  # vectorised per kind, as ObstacleSet.min_signed_distance
            rel = positions[..., None, :] - (g.anchors + moves[:n, g.index])
            h = g.kind.stacked_distance(rel, g.params, g.size) - radii[:n, g.index]
            d = np.minimum(d, h.min(axis=-1, initial=np.inf))
        return d

    def _setup(self) -> None:
        """``obstacle_slots`` slots per kind, or fewer when there are fewer obstacles, but at
        least ``min_slots``: the slots beyond the obstacles hold inert ones. When every obstacle
        has a slot of its own, the slots are fixed for good."""
        ob, most, least = self.obstacle_set, self._most, self._least
        if ob.others:
            other = type(self.obstacles[ob.others[0]]).__name__
            raise ValueError(f"the MPC needs obstacles of registered kinds, got {other}")
        groups = {g.kind.shape: g for g in ob.groups}
        self._slots: List[_Slots] = []
        for shape in sorted(set(groups) | set(least)):
            g = groups.get(shape)
            kind = g.kind if g is not None else obstacle_kind(shape)
            n = 0 if g is None else len(g.index)
            count = max(min(n, most), least.get(shape, (0, 0))[0])
            if count == 0:
                continue
            size = max(0 if g is None else g.size, least.get(shape, (0, 0))[1], kind.min_slot_size)
            members = [] if g is None else [self.obstacles[i] for i in g.index]
            params = (g.params if g is not None and size == g.size else
                      np.array([o.pack(size) for o in members], dtype=float).reshape(n, kind.param_count(size)))
            index = np.zeros(0, dtype=int) if g is None else g.index
            anchors = np.zeros((0, 2)) if g is None else g.anchors
            self._slots.append(_Slots(SlotGroup(kind, count, size), index, params, anchors,
                                      *kind.inert(size)))
        self._fixed_slots = all(s.group.count >= len(s.index) for s in self._slots)

    def _fixed_views(self) -> None:
        """Fixed slots: the parameters and inert slots' numbers are written into the parameter
        vector once; ``_move_fixed_slots`` then writes only the translations (N, n, 2) and region
        radii (N, n) of the slotted obstacles, each where it goes in the vector (``_move_at``,
        ``_radius_at``: one indexed write each)."""
        N, at = self.N, self._at
        slots, where = self._theta_buf[at], np.arange(len(self._theta_buf))[at]
        # where in the parameter vector each obstacle's translation (N, M, 2) and radius (N, M) go
        M = len(self.obstacles)
        self._move_at, self._radius_at = np.zeros((N, M, 2), dtype=np.intp), np.zeros((N, M), dtype=np.intp)
        start = 0
        for s in self._slots:
            n_params, K, k = s.group.count * s.group.kind.param_count(s.group.size), s.group.count, len(s.index)
            end = start + n_params + 3 * N * K
            slots[start:end] = s.padded(s.params, np.zeros((N, k, 2)), np.zeros((N, k)))
            block = where[start:end]
            self._move_at[:, s.index] = block[n_params:n_params + 2 * N * K].reshape(N, K, 2)[:, :k]
            self._radius_at[:, s.index] = block[n_params + 2 * N * K:].reshape(N, K)[:, :k]
            start = end
        # a slot's translation is the obstacle's displacement plus its anchor
        self._anchors = np.array([o.anchor for o in self.obstacles], dtype=float).reshape(-1, 2)
        self._anchor_shift = self._anchors - self._centres
        # the measured obstacles' translations (``_move_fixed_slots``) in flat arrays of (N, M, 2)
        # order: where each element's velocity and reference point are in the measured points
        # [point_j, velocity_j] (M, 2, 2), its lead time and its anchor shift
        j, c = np.divmod(np.arange(2 * M), 2)
        self._take_velocity, self._take_point = np.tile(4 * j + 2 + c, N), np.tile(4 * j + c, N)
        self._lead_flat, self._shift_flat = np.repeat(self._lead, 2 * M), np.tile(self._anchor_shift.ravel(), N)
        self._move_flat = self._move_at.ravel()
        self._moves, self._shifted = np.empty(2 * N * M), np.empty(2 * N * M)
        self._moved = False  # static obstacles: written once, on the first step
        self._slots_rewritten = False

    def _move_fixed_slots(self, t, obstacles) -> None:
        """Every obstacle in a slot of its own: its translation and region radius at each plan
        step (``_predicted_moves``)."""
        if self._static and self._moved and self._forecast is None and (obstacles is None or all(
                a is b for a, b in zip(obstacles, self.obstacles))):
            return
        theta = self._theta_buf
        if obstacles is not None and self._forecast is None and len(obstacles):
            # measured, moving with their velocity (``_predicted_moves``), in flat array operations
            # without broadcasting, into preallocated arrays of (N, M, 2) order:
            # lead_k * velocity + (reference point now + (anchor - reference point as built))
            points = np.concatenate([v for o in obstacles for v in (o.reference_point, o.velocity)])
            moves, shifted = self._moves, self._shifted
            points.take(self._take_velocity, out=moves)
            np.multiply(self._lead_flat, moves, out=moves)
            points.take(self._take_point, out=shifted)
            np.add(shifted, self._shift_flat, out=shifted)
            np.add(moves, shifted, out=moves)
            theta[self._move_flat] = moves
            if not self._moved:   # the radii are 0, written once
                theta[self._radius_at] = self._no_radii
            self._moved = True
            return
        _, moves, radii = self._predicted_moves(t, obstacles)
        theta[self._move_at] = moves + self._anchors
        if radii is not self._no_radii or not self._moved:   # the zeros stay written
            theta[self._radius_at] = radii
        self._moved = self._forecast is None  # a forecast's numbers are rewritten next step

    def _predicted_moves(self, t, obstacles, varying: bool = False):
        """The one place the obstacles' motion over the horizon is computed: each obstacle's
        displacement from its packed shape now (M, 2), at each plan step (N, M, 2) and its region
        radius there (N, M). With a forecast (``step``'s ``predicted`` and ``radii``) the
        displacements are the predicted positions' and the radii the regions'; without one the
        obstacles move with their velocity (constant, as measured) and the radii are 0. A varying
        list (``_varying``) is packed where it is measured: its displacement now is 0."""
        if varying:
            _, velocity, centres = self._measured(obstacles)
            now = np.zeros_like(velocity)
        else:
            now, velocity = self._motion(t, obstacles)
            centres = self._centres
        if self._forecast is None:
            moves = now[None] + self._lead[:, None, None] * velocity[None]
            return now, moves, np.zeros((self.N, len(now))) if varying else self._no_radii
        predicted, radii = self._forecast
        return now, predicted.transpose(1, 0, 2) - centres, radii.T

    def set_forecast(self, predicted, radii, obstacles=None) -> None:
        """Check and keep a step's forecast: positions (M, N, 2) and radii (M, N), or neither;
        M the measured obstacles' count (the built ones' without a measured list)."""
        if predicted is None and radii is None:
            self._forecast = None
            return
        M, N = len(self.obstacles if obstacles is None else obstacles), self.N
        P = np.asarray(predicted, dtype=float)
        R = np.zeros((M, N)) if radii is None else np.asarray(radii, dtype=float)
        if P.shape != (M, N, 2) or R.shape != (M, N):
            raise ValueError(f"step: predicted positions must have shape ({M}, {N}, 2) and radii "
                             f"({M}, {N}), got {P.shape} and {R.shape}")
        if not (np.isfinite(P).all() and np.isfinite(R).all() and (R >= 0).all()):
            raise ValueError("step: predicted positions and radii must be finite, radii >= 0")
        self._forecast = (P, R)

    def _motion(self, t, obstacles):
        """Each obstacle's displacement from its built shape now and its velocity (M, 2): from
        the measured obstacles (in the built order and shapes), else the motion model at t."""
        if obstacles is None:
            off = self.obstacle_set.predicted_offsets(t, np.array([0.0, 1.0]))
            return off[0], off[1] - off[0]
        # a snapshot's present: its reference point, and its velocity (velocity_at(0))
        now = np.array([o.reference_point for o in obstacles], dtype=float).reshape(-1, 2)
        velocity = np.array([o.velocity for o in obstacles], dtype=float).reshape(-1, 2)
        return now - self._centres, velocity

    def _varying(self, obstacles) -> bool:
        """Whether ``obstacles`` is a varying list (what a sensor perceives now: any number and
        outlines) rather than the built obstacles as measured: any list given to an MPC built
        without obstacles, or a list of another length than the built one."""
        return obstacles is not None and (not self.obstacles or len(obstacles) != len(self.obstacles))

    def _measured_obstacles(self, obstacles) -> ObstacleSet:
        """The ``ObstacleSet`` of a varying list for the fallback's clearance check, built at most
        once per step (the slots stack the kinds' parameters directly, ``_measured_slots``)."""
        if self._measured_set[0] is not obstacles:
            self._measured_set = (obstacles, ObstacleSet(list(obstacles)))
        return self._measured_set[1]

    def _measured_slots(self, obstacles):
        """A varying list's obstacles stacked per slot kind, as the built ones are in
        ``_Slots``: (their positions in the list, parameters packed at the slots' size, anchors)
        per slot.
        An obstacle of a kind without slots, or larger than its kind's slots, is refused.
        Each kind's parameters are stacked at the slots' size at once (the kind's ``stack``)."""
        by_kind, others = kind_index(obstacles)
        groups = {kind.shape: index for kind, index in by_kind.items()}
        contents = []
        for s in self._slots:
            index = groups.pop(s.group.kind.shape, None)
            if index is None:
                contents.append((np.zeros(0, dtype=int), s.params[:0], np.zeros((0, 2))))
                continue
            members = [obstacles[i] for i in index]
            size = max(o.slot_size for o in members)
            if size > s.group.size:
                raise ValueError(f"step: a measured {s.group.kind.shape} of size {size}, the MPC's "
                                 f"slots hold size {s.group.size} (min_slots)")
            contents.append((index, s.group.kind.stack(members, s.group.size), anchor_points(members)))
        if groups or others:
            kinds = sorted(groups) or ["an unregistered kind"]
            raise ValueError(f"step: measured obstacles of {', '.join(kinds)}, for which the MPC "
                             f"has no slots (min_slots)")
        return contents

    def _measured(self, obstacles):
        """A varying list's slot contents (``_measured_slots``), velocities and reference points
        (M, 2), computed once per step (the standstill probes' solves reuse them)."""
        if self._measured_list[0] is not obstacles:
            # (M, 2, 2): each obstacle's velocity and reference point, in one array
            both = np.concatenate([np.zeros(0)] + [v for o in obstacles for v in (o.velocity, o.reference_point)])
            both = both.reshape(-1, 2, 2)
            velocity, centres = both[:, 0], both[:, 1]
            self._measured_list = (obstacles, (self._measured_slots(obstacles), velocity, centres))
        return self._measured_list[1]

    def _obstacle_params(self, x, t, obstacles, out: np.ndarray, plan) -> None:
        """More obstacles than slots, or a varying list (``_varying``): the slots' parameters,
        the nearest obstacles of each kind (smallest signed distance, the kind's
        ``stacked_distance``, less the region radius, to the measured position now or to the
        previous plan, at each plan step's predicted obstacle position), moved over the horizon
        and with their region radii as ``_predicted_moves`` gives them, written into ``out`` in
        the order of ``MPCProblem``'s parameters (``_Slots.write``)."""
        varying = self._varying(obstacles)
        contents = (self._measured(obstacles)[0] if varying else
                    [(s.index, s.params, s.anchors) for s in self._slots])
        now, moves, radii = self._predicted_moves(t, obstacles, varying)
        near: Any = None   # (P, off, grow), computed when a kind has more obstacles than slots
        start = 0
        for s, (index, params, anchors) in zip(self._slots, contents):
            if s.group.count < len(index):
                if near is None:   # each obstacle's distance to the robot now and to the previous
                    # plan, step by step (the shifted plan is where this step's half-spaces are taken)
                    near = (x[self._pos][None], now[None], np.zeros((1, len(now))))
                    if plan is not None:
                        near = (np.vstack([near[0], plan[1:], plan[-1:]]),
                                np.concatenate([near[1], moves]), np.vstack([near[2], radii]))
                P, off, grow = near
                rel = P[:, None] - (anchors + off[:, index])
                d = (s.group.kind.stacked_distance(rel, params, s.group.size)
                     - grow[:, index]).min(axis=0)
                sel = np.sort(np.argpartition(d, s.group.count - 1)[:s.group.count])
                index, params, anchors = index[sel], params[sel], anchors[sel]
            end = start + s.group.count * (len(s.inert_params) + 3 * self.N)
            s.write(out[start:end], params, anchors + moves[:, index], radii[:, index])
            start = end
