"""Prediction: the other agents' future positions over the horizon from their track histories, with conformal regions (``kcpmpc.safety``) calibrated on recorded tracks.

Modules: predictors, regions, tracks.
"""
from .predictors import (ConstantTurnRate, ConstantVelocity, LinearPredictor, check_history, check_tracks,
                         make_predictor, padded_history, predictor_names, register_predictor, track_windows,
                         unregister_predictor)
from .regions import (AgentForecaster, DEFAULT_ACI_GAMMA, LaggedACI, MATCH_GATE, ObstacleRegions, PerceivedRun,
                      load_regions, perceived_scores, prediction_scores, save_regions, track_ids)
from .tracks import (MAX_TRACK_BYTES, MAX_TRACK_ROWS, TRACK_COLUMNS, read_tracks_csv)

__all__ = ['ConstantTurnRate', 'ConstantVelocity', 'LinearPredictor', 'check_history', 'check_tracks',
           'make_predictor', 'padded_history', 'predictor_names', 'register_predictor', 'track_windows',
           'unregister_predictor', 'AgentForecaster', 'DEFAULT_ACI_GAMMA', 'LaggedACI', 'MATCH_GATE',
           'ObstacleRegions', 'PerceivedRun', 'load_regions', 'perceived_scores', 'prediction_scores',
           'save_regions', 'track_ids', 'MAX_TRACK_BYTES', 'MAX_TRACK_ROWS', 'TRACK_COLUMNS',
           'read_tracks_csv']
