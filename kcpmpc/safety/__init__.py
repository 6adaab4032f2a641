"""Conformal calibrators: Delta = L Q + eps (Theorem 1).

Modules: conformal, health.
"""
from .conformal import (AdaptiveConformal, ConformalCalibrator, EPS, HorizonCalibrator, geometric_weights,
                        integrated_autocorrelation_time, nonconformity_scores, pac_rank, quantile_interval,
                        split_quantile, weighted_quantile)
from .health import (CalibrationHealth, HEALTH_LEVEL, HEALTH_WINDOW, SHIFT_ACTIONS, ShiftGuard)

__all__ = ['AdaptiveConformal', 'ConformalCalibrator', 'EPS', 'HorizonCalibrator', 'geometric_weights',
           'integrated_autocorrelation_time', 'nonconformity_scores', 'pac_rank', 'quantile_interval',
           'split_quantile', 'weighted_quantile', 'CalibrationHealth', 'HEALTH_LEVEL', 'HEALTH_WINDOW',
           'SHIFT_ACTIONS', 'ShiftGuard']
