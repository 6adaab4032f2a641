"""Tests for kcpmpc.prediction: the predictors, the conformal regions per horizon step, the
lagged ACI and the forecaster a controller runs."""
from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from sklearn.base import BaseEstimator

from kcpmpc.core import Predictor
from kcpmpc.prediction import (AgentForecaster, ConstantTurnRate, ConstantVelocity, LaggedACI, LinearPredictor,
                               ObstacleRegions, load_regions, make_predictor, padded_history,
                               predictor_names, prediction_scores, register_predictor, save_regions,
                               unregister_predictor,
                               track_windows)

DT = 0.1


def turning_track(rng, T, speed=0.1, turn_sd=0.2, switch=0.1):
    """An agent at constant step length whose turn per step is redrawn at random times: the
    synthetic agent with known random turns."""
    p, th, w = rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi), rng.normal(0, turn_sd)
    out = [p.copy()]
    for _ in range(T - 1):
        if rng.random() < switch:
            w = rng.normal(0, turn_sd)
        th += w
        p = p + speed * np.array([np.cos(th), np.sin(th)])
        out.append(p.copy())
    return np.array(out)


def circle_track(T, omega, speed=0.1, start=0.0):
    th = start + omega * np.arange(T)
    d = speed * np.stack([np.cos(th), np.sin(th)], axis=1)
    return np.cumsum(d, axis=0)


# -- predictors -----------------------------------------------------------------------------------
def test_registered_predictors_follow_the_protocol():
    assert predictor_names()[:3] == ("cv", "ctrv", "learned")
    for name in predictor_names():
        assert isinstance(make_predictor(name), Predictor)
    with pytest.raises(ValueError, match="unknown predictor 'nope'; known: cv, ctrv, learned"):
        make_predictor("nope")


def test_constant_velocity_is_exact_on_a_straight_line():
    line = np.arange(8)[:, None] * np.array([0.1, -0.05]) + np.array([1.0, 2.0])
    cv = ConstantVelocity().fit([line], DT)
    out = cv.predict(line[None, :3], 5)
    np.testing.assert_allclose(out[0], line[3:8], atol=1e-12)


@pytest.mark.parametrize("omega", [0.3, -0.15])
def test_ctrv_is_exact_on_a_circle_and_cv_is_not(omega):
    track = circle_track(20, omega)
    ctrv = ConstantTurnRate().fit([track], DT)
    out = ctrv.predict(track[None, :5], 10)
    np.testing.assert_allclose(out[0], track[5:15], atol=1e-12)
    cv = ConstantVelocity().fit([track], DT).predict(track[None, :5], 10)
    assert np.abs(cv[0] - track[5:15]).max() > 0.05


def test_ctrv_of_an_agent_at_rest_stays():
    still = np.tile([1.0, -1.0], (4, 1))
    out = ConstantTurnRate().fit([still], DT).predict(still[None], 3)
    np.testing.assert_array_equal(out[0], np.tile([1.0, -1.0], (3, 1)))


def test_learned_predictor_recovers_a_fixed_turn():
    # every track turns by the same omega per step: d_{t+1} = R(omega) d_t is linear in the
    # history, so the learned model predicts it exactly
    omega = 0.2
    tracks = [circle_track(30, omega, start=s) for s in np.linspace(0, 6, 12)]
    lp = LinearPredictor(window=3, ridge=0.0).fit(tracks, DT)
    test = circle_track(25, omega, start=1.234) + np.array([3.0, -2.0])
    np.testing.assert_allclose(lp.predict(test[None, :3], 10)[0], test[3:13], atol=1e-8)


def test_short_histories_are_padded_with_the_first_position():
    h = np.array([[[1.0, 2.0], [1.5, 2.0]]])
    padded = padded_history(h, 4)
    np.testing.assert_array_equal(padded[0], [[1, 2], [1, 2], [1, 2], [1.5, 2]])
    # one position: the models without a learned drift keep the agent where it is
    for name in ("cv", "ctrv"):
        p = make_predictor(name).fit([circle_track(12, 0.1)], DT)
        np.testing.assert_allclose(p.predict(h[:, :1], 3)[0], np.tile([1.0, 2.0], (3, 1)), atol=1e-9)


def test_predictor_inputs_are_validated_in_one_line():
    cv = ConstantVelocity()
    with pytest.raises(ValueError, match=r"^dt: "):
        cv.fit([circle_track(5, 0.1)], 0.0)
    with pytest.raises(ValueError, match=r"^tracks\[1\]: must have 2 columns"):
        cv.fit([circle_track(5, 0.1), np.zeros((5, 3))], DT)
    cv.fit([circle_track(5, 0.1)], DT)
    with pytest.raises(ValueError, match=r"^history: must be finite"):
        cv.predict(np.full((1, 2, 2), np.nan), 3)
    with pytest.raises(ValueError, match=r"^horizon: "):
        cv.predict(np.zeros((1, 2, 2)), 0)


@pytest.fixture
def frozen_registered():
    yield
    unregister_predictor("frozen")
    assert "frozen" not in predictor_names()


def test_a_users_predictor_is_pluggable_by_name(frozen_registered):

    class Frozen(BaseEstimator):
        def fit(self, tracks, dt):
            self.dt_, self.window_ = dt, 1
            return self

        def predict(self, history, horizon):
            return np.repeat(np.asarray(history)[:, -1:], horizon, axis=1)

    register_predictor("frozen", Frozen)
    assert "frozen" in predictor_names()
    regions = ObstacleRegions("frozen", horizon=4).fit([circle_track(20, 0.1, start=s) for s in range(4)], DT)
    # a frozen agent's k-step error on a 0.1 m/step circle is the chord of k steps
    assert np.all(np.diff(regions.scores_, axis=1) > 0)


def test_track_windows_pair_histories_with_their_futures():
    tr = np.arange(20, dtype=float).reshape(10, 2)
    H, F, g = track_windows([tr, tr[:4]], 3, 2)
    assert H.shape == (6, 3, 2) and F.shape == (6, 2, 2) and set(g) == {0}
    np.testing.assert_array_equal(H[0], tr[:3])
    np.testing.assert_array_equal(F[0], tr[3:5])
    with pytest.raises(ValueError, match="none is long enough"):
        track_windows([tr[:4]], 3, 2)


def test_padded_track_windows_start_as_a_forecaster_issues_them():
    tr = np.arange(20, dtype=float).reshape(10, 2)
    H, F, _ = track_windows([tr], 4, 2, padded=True)
    assert H.shape == (10 - 2 - 1, 4, 2)          # t = 1 .. 7: from the track's second position
    for t in range(1, 8):                           # the history a forecaster holds at time t
        np.testing.assert_array_equal(H[t - 1], padded_history(tr[None, :t + 1], 4)[0])
        np.testing.assert_array_equal(F[t - 1], tr[t + 1:t + 3])
    H0, _, _ = track_windows([tr], 4, 2)
    np.testing.assert_array_equal(H[2:], H0)        # the full windows are the unpadded ones


# -- conformal regions ------------------------------------------------------------------------------
def test_union_radii_are_the_exact_split_quantiles_at_alpha_over_n():
    rng = np.random.default_rng(3)
    tracks = [turning_track(rng, 40) for _ in range(30)]
    N = 8
    regions = ObstacleRegions("ctrv", horizon=N).fit(tracks, DT)
    S = regions.scores_
    n = len(S)
    for confidence in (0.9, 0.95, 0.8):
        alpha = 1 - Fraction(repr(confidence))
        rank = math.ceil((n + 1) * (1 - alpha / N))      # the definition, in exact arithmetic
        expected = np.sort(S, axis=0)[rank - 1] if rank <= n else np.full(N, np.inf)
        np.testing.assert_array_equal(regions.radii(confidence), expected)
    np.testing.assert_array_equal(regions.radii(0.0), np.zeros(N))


def test_scores_are_the_prediction_errors_per_step():
    rng = np.random.default_rng(4)
    tracks = [turning_track(rng, 30) for _ in range(3)]
    cv = ConstantVelocity().fit(tracks, DT)
    S, groups = prediction_scores(cv, tracks, 5)
    H, F, _ = track_windows(tracks, 2, 5)
    manual = np.array([[np.linalg.norm(F[i, k] - (H[i, -1] + (k + 1) * (H[i, -1] - H[i, -2])))
                        for k in range(5)] for i in range(len(H))])
    np.testing.assert_allclose(S, manual, atol=1e-12)
    assert len(groups) == len(S) and set(groups) == {0, 1, 2}


@pytest.mark.parametrize("predictor", ["cv", "ctrv", "learned"])
def test_regions_cover_a_randomly_turning_agent_at_the_nominal_rate(predictor):
    """Monte Carlo: calibration on one window per held-out track (exchangeable with the test
    windows), coverage on fresh agents. The union rule must cover jointly at >= 1 - alpha and each
    step at >= 1 - alpha / N; the normalised single score ("max", sigma = 1) covers jointly at
    about 1 - alpha, neither much less nor much more."""
    rng = np.random.default_rng(11)
    N, alpha, n_cal, n_test = 6, 0.1, 400, 4000
    fit_tracks = [turning_track(rng, 40) for _ in range(40)]
    base = make_predictor(predictor).fit(fit_tracks, DT)
    W = base.window_

    def windows(n):  # one (history, future) window per fresh agent: independent rows
        return prediction_scores(base, [turning_track(rng, W + N) for _ in range(n)], N)[0]

    test = windows(n_test)
    joint_union, joint_max, per_step = [], [], []
    for _ in range(5):
        cal = windows(n_cal)
        regions = ObstacleRegions(base, horizon=N)
        regions.predictor_ = base
        R = regions.fit_scores(cal).radii(1 - alpha)
        joint_union.append(np.mean(np.all(test <= R, axis=1)))
        per_step.append(np.mean(test <= R, axis=0))
        R_max = ObstacleRegions(base, horizon=N, method="max").fit_scores(cal).radii(1 - alpha)
        joint_max.append(np.mean(np.all(test <= R_max, axis=1)))
    sd = math.sqrt(alpha * (1 - alpha) / n_test) + math.sqrt(alpha * (1 - alpha) / n_cal) / math.sqrt(5)
    assert np.mean(joint_union) >= 1 - alpha - 3 * sd
    assert np.mean(per_step, axis=0).min() >= 1 - alpha / N - 3 * math.sqrt(alpha / N / n_test) - 0.01
    assert abs(np.mean(joint_max) - (1 - alpha)) <= 3 * sd + 1 / (n_cal + 1)


def test_regions_validate_before_fitting():
    with pytest.raises(ValueError, match=r"^method: must be one of union, max"):
        ObstacleRegions(method="mean").fit([circle_track(20, 0.1)] * 2, DT)
    with pytest.raises(ValueError, match=r"^tracks: need at least 2 tracks"):
        ObstacleRegions().fit([circle_track(20, 0.1)], DT)
    with pytest.raises(ValueError, match=r"^predictor: unknown predictor"):
        ObstacleRegions("nope").fit([circle_track(20, 0.1)] * 2, DT)


def test_regions_round_trip_through_a_model_file(tmp_path):
    rng = np.random.default_rng(5)
    tracks = [turning_track(rng, 30) for _ in range(10)]
    regions = ObstacleRegions("learned", horizon=5).fit(tracks, DT)
    path = tmp_path / "agents.kcp"
    save_regions(regions, path, {"world": "crowd"})
    back, extra = load_regions(path)
    assert extra == {"world": "crowd"}
    np.testing.assert_array_equal(back.radii(0.9), regions.radii(0.9))
    h = tracks[0][None, :6]
    np.testing.assert_array_equal(back.predict(h), regions.predict(h))
    bad = tmp_path / "bad.kcp"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError) as err:
        load_regions(bad)
    assert "\n" not in str(err.value) and "bad.kcp" in str(err.value)


# -- online adaptation and the forecaster ----------------------------------------------------------
def test_lagged_aci_reaches_its_level_under_a_shift():
    rng = np.random.default_rng(6)
    N, a = 3, 0.05
    aci = LaggedACI(rng.exponential(1.0, (500, N)), a, gamma=0.02, window=400)
    R0 = aci.radii()
    misses = []
    for _ in range(3000):  # the crowd's errors are twice the calibration's
        R = aci.radii()
        e = 2.0 * rng.exponential(1.0, N)
        covered = e <= R
        misses.append(~covered)
        aci.update([e[k:k + 1] for k in range(N)], [covered[k:k + 1] for k in range(N)])
    miss = np.mean(misses[1000:], axis=0)
    assert np.all(np.abs(miss - a) < 0.02)
    assert np.all(aci.radii() > 1.5 * R0)   # the regions grew to the shifted errors


def test_forecaster_counts_coverage_and_skips_static_obstacles():
    tracks = [circle_track(40, 0.0, start=s) for s in (0.0, 1.0, 2.0)]
    regions = ObstacleRegions("cv", horizon=4).fit(tracks, DT)  # straight lines: zero errors
    fc = AgentForecaster(regions, confidence=0.9)
    T, v = 12, np.array([0.1, 0.0])
    for t in range(T):
        now = np.array([[0.0, 0.0] + t * v, [5.0, 5.0]])   # a walker and a static obstacle
        pred, R = fc.observe(now)
        assert pred.shape == (2, 4, 2) and R.shape == (2, 4)
        np.testing.assert_array_equal(pred[1], np.tile([5.0, 5.0], (4, 1)))
        assert np.all(R[1] == 0.0)
        if t >= 1:
            np.testing.assert_allclose(pred[0], now[0] + np.arange(1, 5)[:, None] * v, atol=1e-12)
    cov = fc.coverage()
    # the walker is an agent from t = 1; its step-k predictions resolve at t + k <= T - 1
    assert cov["resolved"] == [T - 1 - k for k in range(1, 5)]
    assert cov["per_step"] == [1.0] * 4
    assert cov["joint"] == 1.0 and cov["horizons"] == T - 1 - 4


def test_a_tracks_history_survives_reordering_births_and_deaths_of_others():
    # the oracle: a forecaster that sees the walker alone, in a list of one
    tracks = [circle_track(40, 0.0, start=s) for s in (0.0, 1.0, 2.0)]
    regions = ObstacleRegions("cv", horizon=4).fit(tracks, DT)
    alone, crowd = AgentForecaster(regions, confidence=0.9), AgentForecaster(regions, confidence=0.9)
    rng = np.random.default_rng(3)
    others = {10: [5.0, 5.0], 11: [-3.0, 1.0]}
    v = np.array([0.1, 0.05])
    for t in range(15):
        walker = np.array([1.0, -1.0]) + t * v
        if t == 4:
            others[12] = [2.0, 2.0]          # a birth
        if t == 7:
            del others[10]                   # a death
        if t == 9:
            others[13] = [0.0, 3.0]
        ids = np.array([7, *others, -1])     # the walker (id 7), the others, an untracked wall
        pos = np.array([walker, *others.values(), [9.0, 0.0]])
        order = rng.permutation(len(ids))     # every step in another order
        pred, R = crowd.observe(pos[order], ids[order])
        p1, R1 = alone.observe(walker[None], np.array([7]))
        w = int(np.flatnonzero(ids[order] == 7)[0])
        np.testing.assert_allclose(pred[w], p1[0], atol=1e-12)
        np.testing.assert_array_equal(R[w], R1[0])
        assert np.all(np.delete(R, w, axis=0) == 0.0)  # the static others and the wall: no region
        if t >= 1:
            np.testing.assert_allclose(pred[w], walker + np.arange(1, 5)[:, None] * v, atol=1e-12)
    assert crowd.coverage() == alone.coverage()
    with pytest.raises(ValueError, match="ids: 1 track ids for 2 positions"):
        crowd.observe(np.zeros((2, 2)), np.array([1]))


def test_track_ids_are_the_perceptions_or_none_for_the_truth():
    from kcpmpc.prediction import track_ids
    from kcpmpc.world import Circle, Wall
    a, b, w = Circle([0.0, 0.0], 0.5), Circle([1.0, 0.0], 0.5), Wall([[0.0, 2.0], [1.0, 2.0]])
    assert track_ids([a, b, w]) is None
    a.track_id, b.track_id = 4, 2
    np.testing.assert_array_equal(track_ids([a, b, w]), [4, 2, -1])


def test_forecaster_misses_when_an_agent_turns_away():
    tracks = [circle_track(40, 0.0, start=s) for s in (0.0, 1.0, 2.0)]
    regions = ObstacleRegions("cv", horizon=2).fit(tracks, DT)
    fc = AgentForecaster(regions, confidence=0.5)
    positions = [[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.2, 0.1], [0.2, 0.2]]  # a right-angle turn
    for p in positions:
        fc.observe(np.array([p]))
    cov = fc.coverage()
    assert cov["resolved"] == [3, 2]
    # step 1: issued at t = 1 (hit), 2 (missed by the turn), 3 (hit); step 2: both cross the turn
    assert cov["per_step"][0] == pytest.approx(2 / 3) and cov["per_step"][1] == 0.0
    assert cov["joint"] == 0.0 and cov["horizons"] == 2


def test_learned_affine_map_is_the_models_rollout():
    # the linear lift's one-product prediction equals rolling the same model out step by step
    from kcpmpc.models import Dictionary, State
    rng = np.random.default_rng(8)
    tracks = [turning_track(rng, 30) for _ in range(8)]
    fast = LinearPredictor(window=4).fit(tracks, DT)
    slow = LinearPredictor(window=4, lift=Dictionary([State()])).fit(tracks, DT)
    h = np.stack([t[:7] for t in tracks])
    np.testing.assert_allclose(fast.predict(h, 10), slow.predict(h, 10), atol=1e-10)


# -- regions calibrated on a perception layer's tracks ---------------------------------------------
def perceived_world(rng, T, M, noise, radius=0.25, shrink=0.0):
    """A synthetic perception run: M randomly turning agents (discs of ``radius``), perceived
    each step as a disc of ``radius - shrink`` about the true centre plus N(0, noise^2) (a track
    per agent, ids 0..M-1, and an untracked wall), the robot moving along a line."""
    from kcpmpc.prediction import PerceivedRun
    from kcpmpc.world import Circle, Wall

    centres = np.stack([turning_track(rng, T) for _ in range(M)], axis=1)       # (T, M, 2)
    perceived = []
    for t in range(T):
        obs = []
        for j in range(M):
            c = Circle(centres[t, j] + rng.normal(0, noise, 2), radius - shrink)
            c.track_id = j
            obs.append(c)
        perceived.append([*obs, Wall([[-9, -9], [9, -9]])])
    robot = np.stack([np.linspace(-6, 6, T), np.zeros(T)], axis=1)
    return PerceivedRun(perceived, centres, np.full(M, radius), robot)


def test_perceived_scores_are_the_promised_clearance_beyond_the_true_one():
    """The score of each window against an independent oracle (shapely): the perceived outline
    (a polygon) moved by the predicted displacement, its distance from the robot's position minus
    the true disc's, at least 0; clutter far from every agent has no window."""
    from shapely.geometry import Point, Polygon as ShapelyPolygon
    from kcpmpc.prediction import PerceivedRun, perceived_scores
    from kcpmpc.world import Polygon

    rng = np.random.default_rng(3)
    T, N = 30, 4
    centres = np.stack([circle_track(T, 0.05), circle_track(T, -0.1, start=1.0) + [3.0, 1.0]], axis=1)
    square = np.array([[-0.2, -0.2], [0.2, -0.2], [0.2, 0.2], [-0.2, 0.2]])
    perceived = []
    for t in range(T):
        obs = []
        for j in range(2):
            o = Polygon(square * rng.uniform(0.7, 1.1) + centres[t, j] + rng.normal(0, 0.03, 2))
            o.track_id = 10 + j
            obs.append(o)
        clutter = Polygon(square + [40.0, 40.0])
        clutter.track_id = 99
        perceived.append([*obs, clutter])
    robot = np.stack([np.linspace(-2, 4, T), np.full(T, -1.5)], axis=1)
    run = PerceivedRun(perceived, centres, [0.25, 0.3], robot)
    cv = ConstantVelocity().fit([centres[:, 0]], DT)
    S, groups = perceived_scores(cv, [run], N)
    expect = []
    for j in range(2):
        pts = np.array([[o for o in step if o.track_id == 10 + j][0].reference_point for step in perceived])
        for t in range(1, T - N):
            o = [o for o in perceived[t] if o.track_id == 10 + j][0]
            P = cv.predict(pts[np.maximum(t - 1 + np.arange(2), 0)][None], N)[0]
            row = []
            for k in range(1, N + 1):
                moved = ShapelyPolygon(o.vertices + (P[k - 1] - pts[t]))
                x = Point(robot[t + k])
                true = x.distance(Point(centres[t + k, j])) - run.radii[j]
                row.append(max(0.0, moved.exterior.distance(x) * (1 if not moved.contains(x) else -1) - true))
            expect.append(row)
    np.testing.assert_allclose(S, np.array(expect), atol=1e-9)
    assert set(groups.tolist()) == {0, 1}   # the clutter track has no window


def test_perceived_regions_cover_the_truth_at_the_nominal_rate():
    """Monte Carlo: regions calibrated on perceived tracks (noisy centres, outlines 5 cm too
    small) cover fresh perceived runs against the truth at >= 1 - alpha / N per step; regions
    calibrated on the true tracks do not (the perception's noise and outline are not in them)."""
    from kcpmpc.prediction import perceived_scores

    rng = np.random.default_rng(8)
    N, alpha = 5, 0.1
    cal = [perceived_world(rng, 60, 6, 0.03, shrink=0.05) for _ in range(8)]
    regions = ObstacleRegions("cv", horizon=N).fit_perceived(cal, DT)
    truth = ObstacleRegions("cv", horizon=N).fit([r.centres[:, j] for r in cal for j in range(6)], DT)
    test = [perceived_world(rng, 60, 6, 0.03, shrink=0.05) for _ in range(12)]
    S, _ = perceived_scores(regions.predictor_, test, N)
    per_step = np.mean(S <= regions.radii(1 - alpha), axis=0)
    assert per_step.min() >= 1 - alpha / N - 3 * math.sqrt(alpha / N / len(S)) - 0.01
    assert np.mean(np.all(S <= regions.radii(1 - alpha), axis=1)) >= 1 - alpha - 0.02
    assert np.mean(S <= truth.radii(1 - alpha), axis=0)[0] < 1 - alpha


def test_fit_perceived_validates_its_runs():
    from kcpmpc.prediction import PerceivedRun

    with pytest.raises(ValueError, match=r"^perceived run: needs true centres"):
        PerceivedRun([[], []], np.zeros((3, 1, 2)), [0.2], np.zeros((2, 2)))
    empty = PerceivedRun([[], [], []], np.zeros((3, 1, 2)), [0.2], np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"^perceived runs: no perceived track"):
        ObstacleRegions("cv").fit_perceived([empty], DT)


def test_default_aci_step_converges_to_the_nominal_rate_on_a_shifted_stream():
    """Monte Carlo: regions calibrated on gently turning agents, run on agents that turn harder
    and walk faster (the shift). The calibrated radii under-cover; with the default ACI step size
    the adaptive regions' per-step coverage over the stream converges to 1 - alpha / N (the lagged
    ACI's long-run guarantee, Gibbs & Candes 2021, Prop. 4.1, one update per resolved step)."""
    from kcpmpc.prediction import DEFAULT_ACI_GAMMA

    rng = np.random.default_rng(21)
    N, conf = 5, 0.9
    regions = ObstacleRegions("cv", horizon=N).fit([turning_track(rng, 60, turn_sd=0.1) for _ in range(60)], DT)
    stream = np.stack([turning_track(rng, 1200, speed=0.15, turn_sd=0.4, switch=0.2) for _ in range(8)], axis=1)
    out = {}
    for gamma in (None, DEFAULT_ACI_GAMMA):
        fc = AgentForecaster(regions, conf, gamma)
        for t in range(len(stream)):
            fc.observe(stream[t])
        out[gamma] = np.array(fc.coverage()["per_step"])
    nominal = 1 - (1 - conf) / N
    assert out[None].min() < nominal - 0.05                      # the shift is real
    assert np.all(np.abs(out[DEFAULT_ACI_GAMMA] - nominal) < 0.01)
