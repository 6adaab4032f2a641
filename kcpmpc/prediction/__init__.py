"""Prediction: the other agents' future positions over the horizon from their track histories,
with conformal regions (``kcpmpc.safety``) calibrated on recorded tracks."""
__all__: list = []
