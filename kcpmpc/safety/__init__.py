"""Conformal calibrators: Delta = L Q + eps (Theorem 1).

Modules: conformal.
"""
from .conformal import (AdaptiveConformal, ConformalCalibrator, EPS, HorizonCalibrator, geometric_weights,
                        integrated_autocorrelation_time, nonconformity_scores, pac_rank, split_quantile,
                        weighted_quantile)

__all__ = ['AdaptiveConformal', 'ConformalCalibrator', 'EPS', 'HorizonCalibrator', 'geometric_weights',
           'integrated_autocorrelation_time', 'nonconformity_scores', 'pac_rank', 'split_quantile',
           'weighted_quantile']
