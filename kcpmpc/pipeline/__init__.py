"""Closed-loop calibration (Algorithm 1, lines 3 to 5) and the model cache.

Modules: calibration, cache, screening.
"""
from .calibration import (CALIBRATION_STEPS, Calibration, DeployedCalibration, MARGIN_TOLERANCE, calibrate,
                          calibrate_deployed, calibrate_from_data, calibration_episode, calibration_task,
                          calibrators, common_slots, default_model, default_training, episode_groups,
                          horizon_errors, margin_for, state_error_calibrators, training_scenarios)
from .cache import (cache_dir, cached_model, code_fingerprint, model_key, system_fingerprint)
from .screening import (Divergence, MAX_DIVERGED_FRACTION, first_divergence, screen_episodes)

__all__ = ['CALIBRATION_STEPS', 'Calibration', 'DeployedCalibration', 'MARGIN_TOLERANCE', 'calibrate',
           'calibrate_deployed', 'calibrate_from_data', 'calibration_episode', 'calibration_task',
           'calibrators', 'common_slots', 'default_model', 'default_training', 'episode_groups',
           'horizon_errors', 'margin_for', 'state_error_calibrators', 'training_scenarios', 'cache_dir',
           'cached_model', 'code_fingerprint', 'model_key', 'system_fingerprint', 'Divergence',
           'MAX_DIVERGED_FRACTION', 'first_divergence', 'screen_episodes']
