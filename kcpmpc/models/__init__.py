"""Recorded data, lifting dictionaries, Koopman models and model files.

Modules: data, dictionary, lifting, encoder, modelfile, bags.
"""
from .data import (DataFileError, FeedbackInputs, FeedbackLaw, RandomInputs, Trajectories, check_columns,
                   check_finite, collect_closed_loop, collect_random, record_episode)
from .dictionary import (BLOCKS, CASADI, Components, Custom, Dictionary, FEATURES, Inputs, Map, NUMPY, Polynomial,
                         Product, RBF, RateLimit, Saturation, State, Trig, angle_trig, embedded_state,
                         free_features, monomials, register_feature, state_blocks)
from .lifting import (AUTO_CANDIDATES, INPUT_DICTIONARIES, KoopmanModel, LIFTS, LIFT_NAMES, RIDGE_PATH,
                      RIDGE_PATH_LIFTS, RIDGE_SLACK, StateRBFLift, ackermann_inputs, bicycle_inputs,
                      evaluate_model, fit_model, horizon_position_errors, input_delay, lift_names, lifted_input,
                      make_model, rate_limited_acker_inputs, rate_limited_diff_inputs, rbf_model,
                      register_input_dictionary, register_lift, saturation_model, select_ridge, state_structure,
                      unicycle_inputs)
from .encoder import (MLPKoopman, MLPLift, mlp_bilinear_model, mlp_model)
from .modelfile import (FORMAT, ModelFileError, VERSION, canonical_json, load_estimator, load_model, model_classes,
                        register_model_class, save_estimator, save_model)
from .bags import (BAG_GAP_STEPS, BAG_SUFFIXES, INPUT_FIELDS, MAX_BAG_BYTES, MAX_BAG_MESSAGES, ODOMETRY,
                   STATE_FIELDS, TWIST_TYPES, align, is_bag, quaternion_yaw, read_bag, read_recorded)

__all__ = ['DataFileError', 'FeedbackInputs', 'FeedbackLaw', 'RandomInputs', 'Trajectories', 'check_columns',
           'check_finite', 'collect_closed_loop', 'collect_random', 'record_episode', 'BLOCKS', 'CASADI',
           'Components', 'Custom', 'Dictionary', 'FEATURES', 'Inputs', 'Map', 'NUMPY', 'Polynomial',
           'Product', 'RBF', 'RateLimit', 'Saturation', 'State', 'Trig', 'angle_trig', 'embedded_state',
           'free_features', 'monomials', 'register_feature', 'state_blocks', 'AUTO_CANDIDATES',
           'INPUT_DICTIONARIES', 'KoopmanModel', 'LIFTS', 'LIFT_NAMES', 'RIDGE_PATH', 'RIDGE_PATH_LIFTS',
           'RIDGE_SLACK', 'StateRBFLift', 'ackermann_inputs', 'bicycle_inputs', 'evaluate_model',
           'fit_model', 'horizon_position_errors', 'input_delay', 'lift_names', 'lifted_input', 'make_model',
           'rate_limited_acker_inputs', 'rate_limited_diff_inputs', 'rbf_model', 'register_input_dictionary',
           'register_lift', 'saturation_model', 'select_ridge', 'state_structure', 'unicycle_inputs',
           'MLPKoopman', 'MLPLift', 'mlp_bilinear_model', 'mlp_model', 'FORMAT', 'ModelFileError', 'VERSION',
           'canonical_json', 'load_estimator', 'load_model', 'model_classes', 'register_model_class',
           'save_estimator', 'save_model', 'BAG_GAP_STEPS', 'BAG_SUFFIXES', 'INPUT_FIELDS', 'MAX_BAG_BYTES',
           'MAX_BAG_MESSAGES', 'ODOMETRY', 'STATE_FIELDS', 'TWIST_TYPES', 'align', 'is_bag',
           'quaternion_yaw', 'read_bag', 'read_recorded']
