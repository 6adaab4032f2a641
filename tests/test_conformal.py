"""Tests for kcpmpc.safety.conformal: exact ranks, coverage, invariances, ACI bound, horizon calibration."""
from __future__ import annotations

import json
import math
from fractions import Fraction

import numpy as np
import pytest

from kcpmpc.safety.conformal import (
    AdaptiveConformal,
    ConformalCalibrator,
    HorizonCalibrator,
    geometric_weights,
    integrated_autocorrelation_time,
    nonconformity_scores,
    pac_rank,
    split_quantile,
    weighted_quantile,
)

N_GRID = [1, 2, 5, 9, 19, 20, 99, 100, 999]
ALPHA_GRID = [0.0, 0.001, 0.01, 0.05, 0.059, 0.1, 0.2, 0.25, 0.3, 0.5, 0.7, 0.9, 0.95, 1.0]


def expected_rank(n: int, alpha: float) -> int:
    return math.ceil((n + 1) * (1 - Fraction(str(alpha))))


def mc_tolerance(p: float, trials: int) -> float:
    """Four binomial standard errors."""
    return 4 * math.sqrt(p * (1 - p) / trials)


# -- exact order statistics ---------------------------------------------------------------------


@pytest.mark.parametrize("n", N_GRID)
def test_split_quantile_is_exact_order_statistic(n):
    rng = np.random.default_rng(n)
    scores = rng.permutation(np.arange(1, n + 1)).astype(float)
    for alpha in ALPHA_GRID:
        k = expected_rank(n, alpha)
        expected = 0.0 if k <= 0 else (math.inf if k > n else float(k))
        assert split_quantile(scores, alpha) == expected, (n, alpha, k)


def test_float_trap_n999_alpha0059():
    assert 1000 * (1 - 0.059) > 941  # the naive computation would give k = 942
    scores = np.random.default_rng(0).permutation(np.arange(1, 1000)).astype(float)
    assert expected_rank(999, 0.059) == 941
    assert split_quantile(scores, 0.059) == 941.0
    assert weighted_quantile(scores, 0.059, np.ones(1000)) == 941.0


def test_integer_ranks_are_not_rounded_up():
    # (n + 1)(1 - alpha) is an integer: k must be exactly that integer.
    for n, alpha, k in [(19, 0.05, 19), (9, 0.1, 9), (99, 0.1, 90), (3, 0.25, 3), (9, 0.3, 7)]:
        assert split_quantile(np.arange(1.0, n + 1), alpha) == float(k)
    assert split_quantile(np.arange(1.0, 11), Fraction(1, 11)) == 10.0  # Fractions used as given


def test_edges():
    alpha = 0.1
    n_min = math.ceil(1 / alpha) - 1  # 9
    assert split_quantile(np.arange(1.0, n_min), alpha) == math.inf  # n too small
    assert split_quantile(np.arange(1.0, n_min + 1), alpha) == float(n_min)  # the largest score
    assert split_quantile([3.0, 1.0, 2.0], 1.0) == 0.0
    assert split_quantile([3.0, 1.0, 2.0], 0.0) == math.inf
    assert split_quantile([5.0], 0.5) == 5.0
    assert split_quantile([5.0], 0.49) == math.inf


# -- Monte Carlo coverage -----------------------------------------------------------------------

DISTRIBUTIONS = {
    "uniform": lambda rng, size: rng.uniform(size=size),
    "exponential": lambda rng, size: rng.exponential(size=size),
    "pareto": lambda rng, size: rng.pareto(1.5, size=size),
    "abs_cauchy": lambda rng, size: np.abs(rng.standard_cauchy(size=size)),
}


@pytest.mark.parametrize("dist", sorted(DISTRIBUTIONS))
@pytest.mark.parametrize("n,alpha", [(19, 0.1), (50, 0.05)])
def test_split_marginal_coverage(dist, n, alpha):
    rng = np.random.default_rng(1234)
    trials = 4000
    draw = DISTRIBUTIONS[dist]
    cal, test = draw(rng, (trials, n)), draw(rng, trials)
    covered = np.mean([t <= split_quantile(c, alpha) for c, t in zip(cal, test)])
    tol = mc_tolerance(1 - alpha, trials)
    assert 1 - alpha - tol <= covered <= 1 - alpha + 1 / (n + 1) + tol
    # Continuous exchangeable scores: coverage is exactly k / (n + 1).
    assert abs(covered - expected_rank(n, alpha) / (n + 1)) <= tol


# -- invariances --------------------------------------------------------------------------------


def test_invariances():
    rng = np.random.default_rng(7)
    scores = rng.exponential(size=57)
    for alpha in [0.05, 0.1, 0.3]:
        q = split_quantile(scores, alpha)
        assert split_quantile(rng.permutation(scores), alpha) == q
        assert split_quantile(3.5 * scores, alpha) == pytest.approx(3.5 * q, rel=1e-15)
    qs = [split_quantile(scores, a) for a in np.linspace(0, 1, 101)]
    assert all(a >= b for a, b in zip(qs, qs[1:]))  # Q does not increase with alpha


def test_weighted_invariances_and_monotonicity():
    rng = np.random.default_rng(8)
    scores = np.round(rng.exponential(size=40), 1)  # ties on purpose
    weights = rng.uniform(0.1, 2.0, size=41)
    for alpha in [0.05, 0.1, 0.3, 0.6]:
        q = weighted_quantile(scores, alpha, weights)
        perm = rng.permutation(40)
        assert weighted_quantile(scores[perm], alpha, np.append(weights[perm], weights[-1])) == q
        assert weighted_quantile(scores, alpha, 10.0 * weights) == q  # normalised inside
    qs = [weighted_quantile(scores, a, weights) for a in np.linspace(0, 1, 101)]
    assert all(a >= b for a, b in zip(qs, qs[1:]))


@pytest.mark.parametrize("n", N_GRID)
def test_equal_weights_equal_split_exactly(n):
    scores = np.random.default_rng(n).exponential(size=n)
    for w in [1.0, 0.1, 1 / 3, 7e-5]:
        for alpha in ALPHA_GRID + list(np.linspace(0, 1, 37)):
            assert weighted_quantile(scores, alpha, np.full(n + 1, w)) == split_quantile(scores, alpha)
    assert np.array_equal(geometric_weights(n, 1.0), np.ones(n + 1))


def test_weighted_never_reached_and_zero_test_weight():
    scores = [1.0, 2.0, 3.0]
    assert weighted_quantile(scores, 0.1, [1, 1, 1, 100]) == math.inf
    assert weighted_quantile(scores, 0.0, [1, 1, 1, 0]) == 3.0
    assert weighted_quantile(scores, 1.0, [1, 1, 1, 1]) == 0.0


def test_geometric_weights():
    w = geometric_weights(3, 0.5)
    assert np.array_equal(w, [0.125, 0.25, 0.5, 1.0])


def test_weighted_cp_under_covariate_shift():
    """X ~ N(0, 1) calibration, N(1, 1) test, score |X| (0.1 + |Z|); ratio w(x) = exp(x - 1/2)."""
    rng = np.random.default_rng(2019)
    n, alpha, trials = 100, 0.1, 2000
    hit_w = hit_s = 0
    for _ in range(trials):
        x, x_test = rng.normal(0, 1, n), rng.normal(1, 1)
        s = np.abs(x) * (0.1 + np.abs(rng.normal(size=n)))
        s_test = abs(x_test) * (0.1 + abs(rng.normal()))
        w = np.exp(np.append(x, x_test) - 0.5)
        hit_w += s_test <= weighted_quantile(s, alpha, w)
        hit_s += s_test <= split_quantile(s, alpha)
    tol = mc_tolerance(1 - alpha, trials)
    assert hit_w / trials >= 1 - alpha - tol
    assert hit_s / trials < 1 - alpha - tol  # split CP under-covers significantly


# -- calibrators --------------------------------------------------------------------------------


def test_calibrator_scores_margin_coverage_and_round_trip():
    rng = np.random.default_rng(3)
    x_pred = rng.normal(size=(200, 4))
    x_true = x_pred + rng.normal(scale=0.1, size=(200, 4))
    cal = ConformalCalibrator(eps=0.01).fit(x_true, x_pred)
    assert cal.n_samples_ == 200
    assert np.allclose(cal.scores_, np.linalg.norm((x_true - x_pred)[:, :2], axis=1))
    full = ConformalCalibrator(norm_indices=None).fit(x_true, x_pred)
    assert np.allclose(full.scores_, np.linalg.norm(x_true - x_pred, axis=1))
    q = cal.quantile(0.9)
    assert q == split_quantile(cal.scores_, 0.1)
    assert cal.margin(0.9, lipschitz=2.0) == pytest.approx(2.0 * q + 0.01)
    assert cal.margin(0.9, eps=0.0) == q
    assert cal.margin(0.0) == 0.0  # no tightening, not even eps
    assert cal.margin(1.0) == math.inf
    fresh_pred = rng.normal(size=(5000, 4))
    fresh_true = fresh_pred + rng.normal(scale=0.1, size=(5000, 4))
    assert abs(cal.coverage(fresh_true, fresh_pred, 0.9) - 0.9) < 0.05
    d = json.loads(json.dumps(cal.to_dict()))
    back = ConformalCalibrator.from_dict(d)
    assert back.get_params() == cal.get_params()
    for c in [0.0, 0.5, 0.8, 0.9, 0.95, 0.99, 1.0]:
        assert back.quantile(c) == cal.quantile(c)
        assert back.margin(c) == cal.margin(c)


def test_calibrator_weighted():
    scores = np.random.default_rng(4).exponential(size=30)
    drift = ConformalCalibrator(rho=0.9).fit_scores(scores)
    w = geometric_weights(30, 0.9)
    assert drift.quantile(0.8) == weighted_quantile(scores, 0.2, w)
    plain = ConformalCalibrator().fit(scores)  # fit(scores) == fit_scores(scores)
    assert plain.quantile(0.8, weights=np.ones(31)) == plain.quantile(0.8)
    back = ConformalCalibrator.from_dict(json.loads(json.dumps(drift.to_dict())))
    assert back.quantile(0.8) == drift.quantile(0.8)


def random_walk_errors(rng, size, horizon):
    """Norms of a 2-D Gaussian random walk: correlated errors growing with the step."""
    steps = rng.normal(scale=0.05, size=(size, horizon, 2))
    return np.linalg.norm(np.cumsum(steps, axis=1), axis=2)


@pytest.mark.parametrize("method,scales", [("union", None), ("max", None), ("max", "sqrt"),
                                           ("max", "median")])
def test_horizon_joint_coverage(method, scales):
    rng = np.random.default_rng(99)
    # n >= N / alpha - 1, so that even the Bonferroni quantiles at alpha / N are finite.
    horizon, n, alpha, trials = 10, 199, 0.1, 1500
    if scales == "sqrt":
        scales = np.sqrt(np.arange(1, horizon + 1))  # data-independent: exactly valid
    covered = []
    for _ in range(trials):
        e = random_walk_errors(rng, n + 1, horizon)
        hc = HorizonCalibrator(horizon, method=method, scales=scales).fit(e[:n])
        assert np.all(np.isfinite(hc.quantiles(1 - alpha)))
        covered.append(hc.joint_coverage(e[n:], 1 - alpha))
    coverage = float(np.mean(covered))
    assert coverage >= 1 - alpha - mc_tolerance(1 - alpha, trials)


def test_horizon_fit_from_states_shapes_margins_and_round_trip():
    rng = np.random.default_rng(5)
    horizon = 6
    x_pred = rng.normal(size=(80, horizon, 3))
    x_true = x_pred + np.cumsum(rng.normal(scale=0.02, size=(80, horizon, 3)), axis=1)
    for method in ["union", "max"]:
        hc = HorizonCalibrator(horizon, method=method, scales="std", eps=0.0).fit(x_true, x_pred)
        assert hc.scores_.shape == (80, horizon) and hc.n_samples_ == 80
        assert np.allclose(hc.scores_, nonconformity_scores(x_true, x_pred))
        q = hc.quantiles(0.9)
        assert q.shape == (horizon,) and np.all(np.isfinite(q)) and np.all(q > 0)
        assert np.allclose(hc.margins(0.9, lipschitz=2.0, eps=0.1), 2.0 * q + 0.1)
        assert np.array_equal(hc.margins(0.0), np.zeros(horizon))
        back = HorizonCalibrator.from_dict(json.loads(json.dumps(hc.to_dict())))
        assert back.get_params() == hc.get_params()
        assert np.array_equal(back.quantiles(0.9), q)
    union = HorizonCalibrator(horizon).fit(x_true, x_pred)
    per_step = [split_quantile(union.scores_[:, i], Fraction(1, 10) / horizon) for i in range(horizon)]
    assert np.array_equal(union.quantiles(0.9), per_step)


# -- calibration-conditional (PAC) ranks --------------------------------------------------------


def binomial_oracle_rank(n: int, confidence: float, delta: float) -> int:
    """Independent oracle (scipy): the smallest k with P(Binomial(n, 1 - alpha) < k) >= 1 - delta,
    and the Beta form of the same statement checked on it (Vovk 2012, Prop. 2a)."""
    from scipy.stats import beta, binom

    ks = np.arange(1, n + 1)
    ok = binom.cdf(ks - 1, n, confidence) >= 1 - delta
    if not ok.any():
        return n + 1
    k = int(ks[ok][0])
    assert beta.sf(confidence, k, n + 1 - k) >= 1 - delta - 1e-9
    assert k == 1 or beta.sf(confidence, k - 1, n + 2 - k) < 1 - delta + 1e-9
    return k


@pytest.mark.parametrize("n", [1, 10, 50, 229, 230, 1000, 1892])
def test_pac_rank_matches_the_binomial_tail_oracle(n):
    for confidence in (0.5, 0.8, 0.9, 0.95, 0.98, 0.99):
        for delta in (0.01, 0.1, 0.5):
            assert pac_rank(n, confidence, delta) == binomial_oracle_rank(n, confidence, delta), \
                (n, confidence, delta)
    assert pac_rank(n, 0.0) == 0 and pac_rank(n, 1.0) == n + 1


def test_pac_rank_effective_sample_size():
    # tau = 2 halves the sample: e = ceil(2 (e_m + 1)) - 1 = 2 e_m + 1 exceedances allowed.
    for confidence in (0.8, 0.95, 0.99):
        e_m = 1000 - pac_rank(1000, confidence, 0.1)
        assert pac_rank(2000, confidence, 0.1, tau=2.0) == 2000 - (2 * e_m + 1)
    assert pac_rank(500, 0.9, 0.1, tau=0.5) == pac_rank(500, 0.9, 0.1)  # never above n
    assert pac_rank(10_000, 0.99, 0.1, tau=10**4) == 10_001  # one effective score: none


def test_pac_quantile_min_samples_and_the_deployed_margin():
    from kcpmpc.pipeline.calibration import calibrate_deployed, Calibration, margin_for

    # 0.99^229 > 0.1 >= 0.99^230: 230 i.i.d. scores are the fewest for (0.99, delta 0.1)
    pac = ConformalCalibrator(guarantee="pac", pac_delta=0.1)
    assert pac.min_samples(0.99) == 230 and pac.min_samples(0.0) == 0 and pac.min_samples(1.0) is None
    assert pac.fit_scores(np.full(229, 0.01)).quantile(0.99) == math.inf  # constant: tau = 1
    assert pac.fit_scores(np.full(230, 0.01)).quantile(0.99) == 0.01
    with pytest.raises(ValueError, match="needs at least 230 calibration scores"):
        margin_for(Calibration(pac.fit_scores(np.full(229, 0.01))), 0.99)
    rng = np.random.default_rng(11)
    scores, groups = rng.exponential(size=1200), np.repeat(np.arange(30), 40)
    pac.fit_scores(scores, groups)
    k = pac_rank(1200, 0.95, 0.1, pac.autocorrelation_time_)
    assert pac.quantile(0.95) == np.sort(scores)[k - 1] >= split_quantile(scores, 0.05)
    assert pac.effective_n_ == math.floor(1200 / max(1.0, pac.autocorrelation_time_))
    assert pac.min_samples(0.99) >= 230
    back = ConformalCalibrator.from_dict(json.loads(json.dumps(pac.to_dict())))
    assert back.get_params() == pac.get_params() and np.array_equal(back.groups_, pac.groups_)
    assert back.quantile(0.95) == pac.quantile(0.95)
    # the deployed margins of both guarantees live side by side, chosen by one_step's guarantee
    cal = Calibration(ConformalCalibrator().fit_scores(scores, groups))
    marginal = calibrate_deployed(None, None, cal, 0.95, progress=False).delta
    cal.one_step.set_params(guarantee="pac")
    assert cal.at(0.95) is None
    assert calibrate_deployed(None, None, cal, 0.95, progress=False).delta == pac.margin(0.95)
    assert margin_for(cal, 0.95) == pac.margin(0.95) > marginal
    back = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert margin_for(back, 0.95) == pac.margin(0.95)
    back.one_step.set_params(guarantee="marginal")
    assert margin_for(back, 0.95) == marginal


def test_pac_horizon_union_takes_delta_over_n_per_step():
    rng = np.random.default_rng(12)
    errors = random_walk_errors(rng, 600, 5)
    hc = HorizonCalibrator(5, guarantee="pac", pac_delta=0.1).fit_scores(errors)
    taus = hc.autocorrelation_times_
    expected = [np.sort(errors[:, i])[pac_rank(600, 1 - Fraction(1, 50), Fraction(1, 50), taus[i]) - 1]
                for i in range(5)]
    assert np.array_equal(hc.quantiles(0.9), expected)
    assert np.all(hc.quantiles(0.9) >= HorizonCalibrator(5).fit_scores(errors).quantiles(0.9))
    assert HorizonCalibrator(5, guarantee="pac").min_samples(0.9) == 1 + math.floor(
        math.log(0.02) / math.log(0.98))
    back = HorizonCalibrator.from_dict(json.loads(json.dumps(hc.to_dict())))
    assert np.array_equal(back.quantiles(0.9), hc.quantiles(0.9))


def test_integrated_autocorrelation_time():
    rng = np.random.default_rng(13)
    assert abs(integrated_autocorrelation_time(rng.normal(size=20_000)) - 1) < 0.1
    assert integrated_autocorrelation_time(np.ones(50)) == 1.0
    # 40 AR(1) episodes, phi = 0.8: tau = (1 + phi) / (1 - phi) = 9
    x = np.zeros((40, 500))
    noise = rng.normal(size=(40, 500))
    x[:, 0] = noise[:, 0] / math.sqrt(1 - 0.64)
    for t in range(1, 500):
        x[:, t] = 0.8 * x[:, t - 1] + noise[:, t]
    groups = np.repeat(np.arange(40), 500)
    assert 7.5 < integrated_autocorrelation_time(x.ravel(), groups) < 10.5
    # an offset per episode is correlation within episodes; interleaved labels see it too
    offsets = np.repeat(rng.normal(size=40), 500) + rng.normal(size=20_000)
    # (the design effect of clusters of 500 with intra-class correlation 1/2: 1 + 499 / 2)
    assert 150 < integrated_autocorrelation_time(offsets, groups) < 400
    assert integrated_autocorrelation_time(offsets, groups.astype(str)) == pytest.approx(
        integrated_autocorrelation_time(offsets, groups))


def test_pac_holds_conditionally_where_marginal_split_does_not():
    # Uniform(0, 1) scores: the coverage of Q conditional on its calibration set is Q itself.
    rng = np.random.default_rng(14)
    trials, n, alpha, delta = 2000, 300, 0.1, 0.1
    sets = rng.uniform(size=(trials, n))
    k_split = math.ceil((n + 1) * (1 - alpha))
    split_cov = np.partition(sets, k_split - 1, axis=1)[:, k_split - 1]
    pac = ConformalCalibrator(guarantee="pac", pac_delta=delta)
    pac_cov = np.array([pac.fit_scores(s).quantile(1 - alpha) for s in sets])
    pac_fail, split_fail = np.mean(pac_cov < 1 - alpha), np.mean(split_cov < 1 - alpha)
    assert pac_fail <= delta + mc_tolerance(delta, trials)
    assert split_fail > 0.35  # about half of the calibration sets fall short
    # correlated episodes (AR(1), phi 0.8, 20 x 30 steps): the effective n keeps the guarantee,
    # the i.i.d. rank on the same scores loses it
    phi, episodes, steps, trials = 0.8, 20, 30, 400
    x = np.zeros((trials, episodes, steps))
    e = rng.normal(size=x.shape)
    x[..., 0] = e[..., 0] / math.sqrt(1 - phi**2)  # stationary, variance 1 / (1 - phi^2)
    for t in range(1, steps):
        x[..., t] = phi * x[..., t - 1] + e[..., t]
    groups = np.repeat(np.arange(episodes), steps)
    k = pac_rank(episodes * steps, 1 - alpha, delta)
    q_eff = np.array([pac.fit_scores(s, groups).quantile(1 - alpha) for s in x.reshape(trials, -1)])
    q_iid = np.sort(x.reshape(trials, -1), axis=1)[:, k - 1]
    cover = np.vectorize(lambda q: _normal_cdf(q * math.sqrt(1 - phi**2)))
    fails_eff, fails_iid = np.mean(cover(q_eff) < 1 - alpha), np.mean(cover(q_iid) < 1 - alpha)
    assert fails_eff <= delta + mc_tolerance(delta, trials) < fails_iid


def _normal_cdf(x: float) -> float:
    return 0.5 * (1 + math.erf(x / math.sqrt(2)))


# -- adaptive conformal inference ---------------------------------------------------------------


def run_aci(aci, next_score, steps):
    for t in range(steps):
        aci.update(next_score(t, aci.quantile()))
    errors = np.asarray(aci.errors_, dtype=float)
    alphas = np.asarray(aci.alphas_)
    assert np.all(alphas >= -aci.gamma - 1e-12) and np.all(alphas <= 1 + aci.gamma + 1e-12)
    assert abs(errors.mean() - aci.alpha) <= aci.miscoverage_bound()
    return errors


def test_aci_step_change():
    rng = np.random.default_rng(21)
    steps, alpha, gamma = 3000, 0.1, 0.01
    base = rng.exponential(size=steps)
    scores = np.where(np.arange(steps) < steps // 2, base, 4.0 * base)
    aci = AdaptiveConformal(alpha=alpha, gamma=gamma, window=300).fit(rng.exponential(size=50))
    errors = run_aci(aci, lambda t, q: scores[t], steps)
    # A static split-CP quantile from the first half under-covers the second half badly ...
    static_q = split_quantile(scores[: steps // 2], alpha)
    assert np.mean(scores[steps // 2:] > static_q) > 3 * alpha
    # ... while ACI's miscoverage on the second half obeys the window bound
    # |sum_{t in W}(alpha - err_t)| = |alpha_end - alpha_start| / gamma <= (1 + 2 gamma) / gamma.
    w = steps // 2
    assert abs(errors[w:].mean() - alpha) <= (1 + 2 * gamma) / (gamma * w)


def test_aci_adversarial_sequences():
    def alternate(t, q):  # just above Q, then just below (or at) Q
        if t % 2 == 0:
            return 1.0 if math.isinf(q) else q * 1.001 + 1e-9
        return 0.0 if math.isinf(q) else q

    def always_above(t, q):
        return 1e3 if math.isinf(q) else q + 1.0

    def zeros(t, q):  # Q = 0 covers a zero score: only the empty-set convention keeps alpha_t bounded
        return 0.0

    for gamma in [0.005, 0.05]:
        for adversary in [alternate, always_above, zeros]:
            for steps in [500, 2000]:
                aci = AdaptiveConformal(alpha=0.1, gamma=gamma).fit()
                run_aci(aci, adversary, steps)


def test_aci_quantile_conventions():
    aci = AdaptiveConformal(alpha=0.2, gamma=0.1).fit([1.0, 2.0, 3.0, 4.0])
    assert aci.quantile() == 4.0  # k = ceil(5 * 0.8) = 4
    assert aci.margin(lipschitz=2.0, eps=0.5) == 8.5
    aci.alpha_t = 0.0
    assert aci.quantile() == math.inf and aci.margin() == math.inf
    aci.alpha_t = 1.0
    assert aci.quantile() == 0.0 and aci.margin(eps=0.5) == 0.0
    assert AdaptiveConformal().fit().quantile() == math.inf  # no history yet


# -- bad inputs ---------------------------------------------------------------------------------


@pytest.mark.parametrize("call,match", [
    (lambda: split_quantile([], 0.1), "scores"),
    (lambda: split_quantile([[1.0, 2.0]], 0.1), "scores"),
    (lambda: split_quantile([1.0, np.nan], 0.1), "scores"),
    (lambda: split_quantile([1.0, np.inf], 0.1), "scores"),
    (lambda: split_quantile(["a"], 0.1), "scores"),
    (lambda: split_quantile([1.0], -0.1), "alpha"),
    (lambda: split_quantile([1.0], 1.5), "alpha"),
    (lambda: split_quantile([1.0], float("nan")), "alpha"),
    (lambda: split_quantile([1.0], True), "alpha"),
    (lambda: split_quantile([1.0], "0.1"), "alpha"),
    (lambda: weighted_quantile([1.0, 2.0], 0.1, [1.0, 1.0]), "weights"),
    (lambda: weighted_quantile([1.0, 2.0], 0.1, [1.0, -1.0, 1.0]), "weights"),
    (lambda: weighted_quantile([1.0, 2.0], 0.1, [1.0, np.inf, 1.0]), "weights"),
    (lambda: weighted_quantile([1.0, 2.0], 0.1, [0.0, 0.0, 0.0]), "weights"),
    (lambda: weighted_quantile([1.0, 2.0], 2.0, [1.0, 1.0, 1.0]), "alpha"),
    (lambda: geometric_weights(3, 0.0), "rho"),
    (lambda: geometric_weights(3, 1.5), "rho"),
    (lambda: geometric_weights(-1, 0.5), "n"),
    (lambda: ConformalCalibrator().fit(np.zeros((3, 2)), np.zeros((4, 2))), "x_pred"),
    (lambda: ConformalCalibrator().fit(np.zeros(3), np.zeros(3)), "x_true"),
    (lambda: ConformalCalibrator(norm_indices=(0, 5)).fit(np.zeros((3, 2)), np.zeros((3, 2))),
     "norm_indices"),
    (lambda: ConformalCalibrator(eps=-1.0).fit_scores([1.0]), "eps"),
    (lambda: ConformalCalibrator().fit_scores([1.0]).quantile(1.2), "confidence"),
    (lambda: ConformalCalibrator().fit_scores([1.0]).margin(0.9, lipschitz=0.0), "lipschitz"),
    (lambda: ConformalCalibrator().fit_scores([1.0]).quantile(0.5, weights=[1.0]), "weights"),
    (lambda: ConformalCalibrator().quantile(0.5), "fitted"),
    (lambda: ConformalCalibrator(guarantee="conditional").fit_scores([1.0]), "guarantee"),
    (lambda: ConformalCalibrator(guarantee="pac", pac_delta=1.0).fit_scores([1.0]), "pac_delta"),
    (lambda: ConformalCalibrator(guarantee="pac", pac_delta=0.0).fit_scores([1.0]), "pac_delta"),
    (lambda: ConformalCalibrator(guarantee="pac", rho=0.9).fit_scores([1.0]), "rho"),
    (lambda: ConformalCalibrator(guarantee="pac").fit_scores([1.0]).quantile(0.5, weights=[1, 1]),
     "weights"),
    (lambda: ConformalCalibrator().fit_scores([1.0, 2.0], groups=[0]), "groups"),
    (lambda: ConformalCalibrator().fit_scores([1.0, 2.0], groups=[0, np.nan]), "groups"),
    (lambda: HorizonCalibrator(2, guarantee="PAC").fit(np.ones((3, 2))), "guarantee"),
    (lambda: pac_rank(10, 0.9, delta=0.0), "delta"),
    (lambda: pac_rank(10, 0.9, tau=0.0), "tau"),
    (lambda: ConformalCalibrator.from_dict({"class": "HorizonCalibrator"}), "d must"),
    (lambda: HorizonCalibrator(0).fit(np.ones((3, 1))), "horizon"),
    (lambda: HorizonCalibrator(2).fit(np.zeros((3, 2)), np.zeros((3, 2))), "x_true"),
    (lambda: HorizonCalibrator(2, method="sum").fit(np.ones((3, 2))), "method"),
    (lambda: HorizonCalibrator(3).fit(np.ones((3, 2))), "scores"),
    (lambda: HorizonCalibrator(2, method="max", scales=[1.0]).fit(np.ones((3, 2))), "scales"),
    (lambda: HorizonCalibrator(2, method="max", scales="median").fit(np.zeros((3, 2))), "scales"),
    (lambda: HorizonCalibrator(2).fit(np.ones((3, 2))).joint_coverage(np.ones((3, 3)), 0.9),
     "errors"),
    (lambda: AdaptiveConformal(alpha=1.5).fit(), "alpha"),
    (lambda: AdaptiveConformal(gamma=0.0).fit(), "gamma"),
    (lambda: AdaptiveConformal(window=0).fit(), "window"),
    (lambda: AdaptiveConformal().fit().update(np.nan), "score"),
])
def test_bad_inputs_raise_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()
