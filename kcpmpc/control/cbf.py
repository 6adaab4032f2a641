"""A distance-based CBF-QP safety filter over a goal-seeking nominal command: the peer that
kcpmpc is measured against on IR-SIM worlds (written from the standard formulation, Ames et al.
2017, "Control barrier function based quadratic programs for safety critical systems").

The controlled point p is the robot's position for an omnidirectional robot and, for a
differential drive (and, through its angular rate, a car), the look-ahead point
p = (x, y) + l (cos th, sin th), whose velocity is linear in the input u = (v, w):

    p_dot = J(th) u,   J(th) = [[cos th, -l sin th], [sin th, l cos th]]

(omni: u = (v_forward, v_lateral), J(th) the rotation by th). For every obstacle o, with p_o the
centre of its bounding circle when that is the obstacle (a circle: d = r_o + R) or else its
nearest point, from the obstacle's half-space at p (d = R), R the robot's disc about p (its
radius plus l) plus a margin, and v_o the obstacle's measured velocity:

    h = ||p - p_o||^2 - d^2,   h_dot = 2 (p - p_o)' (J u - v_o) >= -alpha h

and the QP   min (u - u_nom)' W (u - u_nom)   s.t. those rows and the input box (the velocity
limits intersected with the acceleration window u_prev +- acce dt), W = diag(1 / range^2) so the
inputs weigh alike. The nominal command drives p toward the target at up to the robot's speed,
u_nom = J^-1 k (target - p), clipped. A car (input (v, steer)) is filtered as (v, w) with
|w| <= |v| tan(steer_max) / L and steered by steer = atan(w L / v).

An infeasible QP (no input keeps every row) applies the most braking input of the box, and is
counted in ``infeasible``. ``u_prev`` (the velocity the robot drives with now) sets the
acceleration window when ``acce`` is given; a car's steering window is applied to the steering
angle after the conversion.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np
import osqp
import scipy.sparse as sp

from ..world import Obstacle

__all__ = ["CBFQP"]


class CBFQP:
    """The safety filter for one robot. ``kinematics`` is ``diff``, ``omni`` or ``acker``;
    ``__call__(x, target, obstacles, u_prev)`` returns the input (n_u,)."""

    def __init__(self, kinematics: str, u_lower: Sequence[float], u_upper: Sequence[float],
                 radius: float, dt: float, alpha: float = 1.0, lookahead: float = 0.1,
                 gain: float = 1.0, margin: float = 0.02, acce: Optional[Sequence[float]] = None,
                 wheelbase: float = 1.0):
        if kinematics not in ("diff", "omni", "acker"):
            raise ValueError(f"kinematics must be diff, omni or acker, got {kinematics!r}")
        self.kinematics = kinematics
        self.u_lower, self.u_upper = np.asarray(u_lower, float), np.asarray(u_upper, float)
        self.lookahead = 0.0 if kinematics == "omni" else float(lookahead)
        self.R = float(radius) + self.lookahead + float(margin)
        self.dt, self.alpha, self.gain = float(dt), float(alpha), float(gain)
        self.acce = None if acce is None else np.asarray(acce, float)
        self.wheelbase = float(wheelbase)
        self.infeasible = 0

    def point(self, x: np.ndarray) -> np.ndarray:
        """The controlled point p (the look-ahead point of a diff drive or car)."""
        th = x[2]
        return x[:2] + self.lookahead * np.array([math.cos(th), math.sin(th)])

    def _jacobian(self, th: float) -> np.ndarray:
        c, s = math.cos(th), math.sin(th)
        if self.kinematics == "omni":
            return np.array([[c, -s], [s, c]])
        return np.array([[c, -self.lookahead * s], [s, self.lookahead * c]])

    def _box(self, u_prev: Optional[np.ndarray]):
        """The input box: the limits intersected with the acceleration window (native inputs)."""
        lo, hi = self.u_lower.copy(), self.u_upper.copy()
        if self.acce is not None and u_prev is not None:
            lo = np.maximum(lo, u_prev - self.acce * self.dt)
            hi = np.minimum(hi, u_prev + self.acce * self.dt)
        return lo, np.maximum(hi, lo)

    def nominal(self, x: np.ndarray, target: np.ndarray) -> np.ndarray:
        """u_nom = J^-1 k (target - p), the point velocity capped at the robot's top speed."""
        p = self.point(x)
        speed = float(self.u_upper[0]) if self.kinematics != "omni" else float(np.linalg.norm(self.u_upper))
        vp = self.gain * (np.asarray(target, float) - p)
        n = float(np.linalg.norm(vp))
        if n > speed:
            vp *= speed / n
        if self.kinematics != "omni" and self.lookahead == 0.0:
            raise ValueError("a diff drive needs a look-ahead > 0")
        return np.linalg.solve(self._jacobian(x[2]), vp)

    def rows(self, x: np.ndarray, obstacles: Sequence[Obstacle]):
        """The CBF rows G u >= b, one per obstacle."""
        p = self.point(x)
        J = self._jacobian(x[2])
        G, b = [], []
        for ob in obstacles:
            if ob.exact_bounding_circle:  # a disc: its centre and radius
                centre, r_o = ob.bounding
                p_o, d = centre + ob.displacement(0.0), r_o + self.R
            else:  # nearest point of the shape: p - sd * a, with the unit normal a at p
                a, c = ob.halfspace(p, 0.0)
                p_o, d = p - (a @ p + c) * a, self.R
            v_o = ob.velocity_at(0.0)
            e = p - p_o
            h = float(e @ e) - d * d
            G.append(2.0 * e @ J)
            b.append(2.0 * float(e @ v_o) - self.alpha * h)
        return np.array(G).reshape(-1, 2), np.array(b)

    def __call__(self, x, target, obstacles: Sequence[Obstacle], u_prev=None) -> np.ndarray:
        x = np.asarray(x, float)
        lo, hi = native = self._box(None if u_prev is None else np.asarray(u_prev, float))
        if self.kinematics == "acker":  # filtered as (v, w): w within the steering limit at v
            v_top = max(abs(lo[0]), abs(hi[0]))
            w_max = v_top * math.tan(max(abs(self.u_lower[1]), abs(self.u_upper[1]))) / self.wheelbase
            lo, hi = np.array([lo[0], -w_max]), np.array([hi[0], w_max])
        u_nom = np.clip(self.nominal(x, target), lo, hi)
        G, b = self.rows(x, obstacles)
        W = 1.0 / np.maximum(self.u_upper - self.u_lower, 1e-6) ** 2
        if self.kinematics == "acker":
            W[1] = 1.0 / max(hi[1] - lo[1], 1e-6) ** 2
        A = sp.csc_matrix(np.vstack([np.eye(2), G]))
        solver = osqp.OSQP()
        solver.setup(P=sp.csc_matrix(np.diag(2.0 * W)), q=-2.0 * W * u_nom, A=A,
                     l=np.concatenate([lo, b]), u=np.concatenate([hi, np.full(len(b), np.inf)]),
                     verbose=False, eps_abs=1e-6, eps_rel=1e-6, polishing=False)
        res = solver.solve(raise_error=False)
        if res.info.status_val not in (1, 2) or not np.all(np.isfinite(res.x)):
            self.infeasible += 1
            u = np.clip(np.zeros(2), lo, hi)  # brake as hard as the box allows
        else:
            u = np.clip(res.x, lo, hi)
        if self.kinematics == "acker":
            v, w = float(u[0]), float(u[1])
            steer = math.atan(w * self.wheelbase / v) if abs(v) > 1e-3 else 0.0
            u = np.array([v, float(np.clip(steer, native[0][1], native[1][1]))])
        return u
