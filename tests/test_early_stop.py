"""Early-stopping calibration: the quantile's order-statistic interval (Monte Carlo coverage) and
a calibration stopped by it against the full run's margin."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from kcpmpc.pipeline import EARLY_STOP_BATCH, calibrate, default_training, margin_for
from kcpmpc.safety.conformal import quantile_interval
from kcpmpc.world import example_path, load_scenario


def test_interval_covers_the_population_quantile():
    rng = np.random.default_rng(0)
    truth = norm.ppf(0.98)
    covered = [lo <= truth <= hi for lo, hi in (quantile_interval(rng.normal(size=800), 0.98)
                                                  for _ in range(400))]
    assert np.mean(covered) >= 0.93
    lo, hi = quantile_interval(rng.normal(size=20), 0.98)
    assert hi == np.inf                                # too few scores: not determined
    narrow = quantile_interval(rng.normal(size=20000), 0.98)
    wide = quantile_interval(rng.normal(size=20000), 0.98, tau=10)
    assert wide[1] - wide[0] > narrow[1] - narrow[0]    # correlated scores: a wider interval


@pytest.mark.slow
def test_early_stopped_calibration_against_the_full_run():
    like = load_scenario(example_path("noisy_crossing"))
    model, _ = default_training(like, n_episodes=20, steps=30, progress=False)
    n, tolerance, confidence = 3 * EARLY_STOP_BATCH, 0.01, 0.9
    kw = dict(n_scenarios=n, max_steps=80, horizon=None, progress=False, jobs=1)
    early = calibrate(model, like, confidence=confidence, tolerance=tolerance, **kw)
    full = calibrate(model, like, **kw)
    record = early.runs["early_stop"]
    assert early.runs["n_scenarios"] == record["episodes"] < full.runs["n_scenarios"] == n
    assert abs(record["quantiles"][-1] - record["quantiles"][-2]) <= tolerance
    m_early, m_full = margin_for(early.one_step, confidence), margin_for(full.one_step, confidence)
    assert abs(m_early - m_full) <= tolerance
    assert np.array_equal(early.one_step.scores_, full.one_step.scores_[:early.one_step.n_samples_])
