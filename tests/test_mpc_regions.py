"""The MPC tightened per obstacle and step by conformal region radii R_jk (kcpmpc.prediction):
h_j + slack >= Delta_k + R_jk, checked independently with shapely on the planned positions."""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from kcpmpc.control.mpc import MPC, MPCSettings
from kcpmpc.world.obstacles import Circle, Polygon

N = 8
DELTA = 0.05
RADIUS = 0.1


def obstacles():
    return [Circle([1.0, 0.15], 0.25, velocity=[-0.3, 0.0]),
            Polygon([[0.6, -0.9], [1.0, -0.9], [1.0, -0.6], [0.6, -0.6]], velocity=[0.0, 0.25]),
            Circle([3.0, 3.0], 0.2)]


def forecast(obs, dt):
    """Predicted reference points that turn away from constant velocity, radii growing per step."""
    k = np.arange(1, N + 1)[:, None]
    P = np.array([o.reference_point + k * dt * o.velocity for o in obs])
    P[0] += np.column_stack([np.zeros(N), -0.02 * np.arange(1, N + 1) ** 1.5])   # curving down
    R = np.array([0.02 * np.arange(1, N + 1), 0.03 * np.arange(1, N + 1), np.zeros(N)])
    return P, R


def clearances(obs, plan, P):
    """Shapely's distance from each planned position p_k to each obstacle moved to its
    predicted reference point at step k (M, N), less the robot radius."""
    out = np.empty((len(obs), N))
    for j, o in enumerate(obs):
        for k in range(N):
            moved = o.translated(P[j, k] - o.reference_point)
            geom = shapely.Polygon(moved.outline(0.0, n=4096)[0])   # a circle's to 1e-7 m
            point = shapely.Point(plan[k + 1])
            d = geom.exterior.distance(point)
            out[j, k] = (-d if geom.contains(point) else d) - RADIUS
    return out


def make(model, system, obs, constraint, slots=16):
    return MPC(model, system, obs, radius=RADIUS, delta=DELTA,
               settings=MPCSettings(horizon=N, constraint=constraint, obstacle_slots=slots))


def test_zero_radii_with_the_constant_velocity_positions_give_todays_qp(unicycle_bilinear, unicycle):
    obs = obstacles()
    x, ref = np.array([0.0, 0.0, 0.0]), np.array([2.0, 0.0])
    for slots in (16, 1):   # fixed slots and the nearest-first choice
        mpc = make(unicycle_bilinear, unicycle, obs, "halfspace", slots)
        k = np.arange(1, N + 1)[:, None]
        P = np.array([o.reference_point + k * unicycle.dt * o.velocity for o in obs])
        a = mpc.qp_data(x, ref, 0.0, obs)
        b = mpc.qp_data(x, ref, 0.0, obs, predicted=P, radii=np.zeros((3, N)))
        for u, v in zip(a, b):
            u, v = (u.toarray(), v.toarray()) if hasattr(u, "toarray") else (u, v)
            np.testing.assert_allclose(u, v, rtol=0, atol=1e-12)


@pytest.mark.parametrize("constraint", ["halfspace", "nonlinear"])
@pytest.mark.parametrize("slots", [16, 2])
def test_qp_and_nlp_keep_delta_plus_the_region_radius(unicycle_bilinear, unicycle, constraint, slots):
    obs = obstacles()
    P, R = forecast(obs, unicycle.dt)
    mpc = make(unicycle_bilinear, unicycle, obs, constraint, slots)
    x, ref, t = np.array([0.0, 0.0, 0.0]), np.array([2.5, 0.0]), 0.0
    tightest = []
    for _ in range(4):
        step = mpc.step(x, ref, t, obs, predicted=P, radii=R)
        assert step.status.ok and not step.slack_active
        c = clearances(obs, step.plan, P)
        assert np.all(c >= DELTA + R - 1e-4), (c - DELTA - R).min()
        tightest.append((c - DELTA - R)[:2].min())
        x = unicycle.step(x, step.u)
    # the radii bind: a plan without them comes closer than Delta + R_jk somewhere
    plain = make(unicycle_bilinear, unicycle, obs, constraint, slots)
    x = np.array([0.0, 0.0, 0.0])
    violated = False
    for _ in range(4):
        step = plain.step(x, ref, t, obs, predicted=P)
        violated |= bool(np.any(clearances(obs, step.plan, P) < DELTA + R - 1e-3))
        x = unicycle.step(x, step.u)
    assert violated


def test_forecast_shapes_and_values_are_checked(unicycle_bilinear, unicycle):
    obs = obstacles()
    mpc = make(unicycle_bilinear, unicycle, obs, "halfspace")
    P, R = forecast(obs, unicycle.dt)
    x, ref = np.zeros(3), np.array([1.0, 0.0])
    with pytest.raises(ValueError, match=r"predicted positions must have shape \(3, 8, 2\)"):
        mpc.step(x, ref, 0.0, obs, predicted=P[:2], radii=R[:2])
    with pytest.raises(ValueError, match="radii >= 0"):
        mpc.step(x, ref, 0.0, obs, predicted=P, radii=-R - 1)
