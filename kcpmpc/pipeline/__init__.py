"""Closed-loop calibration (Algorithm 1, lines 3 to 5) and the model cache.

Modules: calibration, cache, screening.
"""
from .calibration import (CALIBRATION_STEPS, CALIBRATION_TOLERANCE, Calibration, DeployedCalibration,
                          EARLY_STOP_BATCH, EARLY_STOP_MIN_EPISODES, MARGIN_TOLERANCE, calibrate,
                          calibrate_deployed, calibrate_from_data, calibration_conditions, calibration_episode,
                          calibration_task, calibrators, check_conditions, check_task, common_slots,
                          condition_differences, default_model, default_training, episode_groups, horizon_errors,
                          margin_for, scenario_conditions, state_error_calibrators, training_scenarios)
from .cache import (cache_dir, cached_model, code_fingerprint, model_key, system_fingerprint)
from .screening import (Divergence, MAX_DIVERGED_FRACTION, first_divergence, screen_episodes)

__all__ = ['CALIBRATION_STEPS', 'CALIBRATION_TOLERANCE', 'Calibration', 'DeployedCalibration',
           'EARLY_STOP_BATCH', 'EARLY_STOP_MIN_EPISODES', 'MARGIN_TOLERANCE', 'calibrate',
           'calibrate_deployed', 'calibrate_from_data', 'calibration_conditions', 'calibration_episode',
           'calibration_task', 'calibrators', 'check_conditions', 'check_task', 'common_slots',
           'condition_differences', 'default_model', 'default_training', 'episode_groups', 'horizon_errors',
           'margin_for', 'scenario_conditions', 'state_error_calibrators', 'training_scenarios', 'cache_dir',
           'cached_model', 'code_fingerprint', 'model_key', 'system_fingerprint', 'Divergence',
           'MAX_DIVERGED_FRACTION', 'first_divergence', 'screen_episodes']
